"""Link capacity (firmware_protocol.capacity) with numbers checked by hand, and the refusal in
`design` and `control` of a loop the link cannot carry."""
from __future__ import annotations

import pytest

from firmware_protocol import capacity as cap

ROOT_RIG = "plant_emulator/rigs/steel-cantilever.toml"


def test_classic_frame_bits_by_hand():
    # 8 data bytes: SOF 1 + ID 11 + RTR/IDE/r0 3 + DLC 4 + 64 + CRC 15 + delim 1 + ACK 2 + EOF 7 + IFS 3 = 111;
    # stuffed region SOF..CRC = 34 + 64 = 98 bits -> at most floor(97 / 4) = 24 stuff bits: 135.
    assert cap.classic_frame_bits(8) == (111, 135)
    assert cap.classic_frame_bits(0) == (47, 47 + 8)


def test_fd_frame_time_by_hand():
    # 8 bytes, 1 / 5 Mbit/s: nominal 17 + 13 + 4 stuff = 34 bits = 34 us; data phase ESI 1 + DLC 4 + 64
    # + stuff count 4 + CRC 17 + fixed stuff ceil(21 / 4) = 6 + dynamic floor(85 / 4) - 4 = 17 -> 113 bits = 22.6 us.
    assert cap.fd_frame_time(8, 1e6, 5e6) == pytest.approx(56.6e-6)
    # no bit-rate switch: all 147 bits at 1 Mbit/s
    assert cap.fd_frame_time(8, 1e6, 1e6) == pytest.approx(147e-6)


def test_classic_can_at_5_khz_is_beyond_1_mbit():
    """1 output, 4 inputs (the built-in rig): SETPOINT 1 frame + SAMPLE time part + 2 channel frames
    = 4 frames a cycle, 20,000 frames/s + 3 x (50 + 10) status frames/s = 20,180; at 135 us each,
    272 % of a 1 Mbit/s bus. Highest rate: (1 - 180 x 135e-6) / (4 x 135e-6) = 1806.8 -> 1806 Hz."""
    load = cap.loop_load("can", 1, 4, 5000, bitrate=1e6)
    assert load.detail["frames_per_cycle"] == 4 and load.detail["frames_per_s"] == 20180
    assert load.utilisation == pytest.approx(20180 * 135e-6)
    assert not load.fits and load.max_rate_hz == 1806
    assert cap.loop_load("can", 1, 4, 1806, bitrate=1e6).fits
    assert not cap.loop_load("can", 1, 4, 1807, bitrate=1e6).fits


def test_serial_at_5_khz_is_beyond_1_mbaud():
    """Serial: SAMPLE time part 8 + 8 = 16 bytes, channels 4 + 8 = 12 + 8 = 20 bytes: 36 bytes a
    cycle to the controller (SETPOINT 6 + 2 + 8 = 16 bytes back); 36 x 5000 + 3 x 16 x 50 = 182,400 B/s
    against 1 Mbaud / 10 = 100,000 B/s. Highest rate: (100,000 - 2,400) / 36 = 2711 Hz."""
    load = cap.loop_load("serial", 1, 4, 5000, baudrate=1e6)
    assert load.detail["bytes_per_cycle"] == {"sample": 36, "setpoint": 16}
    assert load.detail["bytes_per_s_to_controller"] == 182400
    assert load.utilisation == pytest.approx(1.824)
    assert load.max_rate_hz == 2711 and not load.fits


def test_fd_frames_are_padded_and_counted():
    # 1 output: 6 + 2 = 8 bytes; 4 inputs: time 8 and 4 + 8 = 12 -> both padded to 12
    assert cap.set_frames("canfd", 1, 4) == ([8], [12, 12])
    assert cap.set_frames("can", 2, 3) == ([8, 8], [8, 8, 8])
    assert cap.set_frames("serial", 30, 31) == ([64, 8], [8, 64, 6])


def test_urls_exempt_and_assumed():
    for url in ("pty", "serial:///dev/pts/4", "can://udp_multicast/239.74.163.2", "can://virtual/x",
                "can://socketcan/vcan0", "loop://"):
        assert cap.link_load(url, 1, 4, 5000).exempt, url
    load = cap.link_load("can://socketcan/can0", 1, 4, 5000)
    assert load.assumed and not load.fits and "1806 Hz" in load.describe()
    assert cap.link_load("can://socketcan/can0?fd=true&bitrate=1000000&data_bitrate=5000000", 1, 4, 5000).fits
    assert cap.link_load("serial:///dev/ttyUSB0?baudrate=3000000", 1, 4, 5000).fits


def test_design_and_control_refuse_naming_the_rate_that_fits(tmp_path, cli):
    rig = tmp_path / "can.toml"
    rig.write_text(open(ROOT_RIG).read().replace('url = "auto"', 'url = "can://socketcan/can0?bitrate=1000000"'))
    r = cli("design", str(rig), "-o", str(tmp_path / "d.npz"))
    assert r.returncode == 2 and "1806 Hz" in r.stderr and "Traceback" not in r.stderr
    r = cli("design", ROOT_RIG, "-o", str(tmp_path / "ok.npz"))
    assert r.returncode == 0 and "not checked" in r.stdout
    r = cli("control", str(tmp_path / "ok.npz"), "--link", "serial:///dev/ttyUSB7?baudrate=115200")
    assert r.returncode == 2 and "253 Hz" in r.stderr
