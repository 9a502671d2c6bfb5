"""rerun logging of the runtime loop, off the loop.

The loop calls :meth:`RingLog.row` (a few array stores, no allocation, no rerun call); a sender
thread takes whole batches every ``period`` seconds and sends them with ``rr.send_columns`` on the
timeline ``t`` (device time of the sample, seconds), which the emulator's ground truth shares.
If the sender falls a whole ring behind, the oldest rows are overwritten and counted as dropped.

Entity paths (the README lists them): ``/controller/sensors`` (readings, m/m or m),
``/controller/modal/estimated`` (observer's modal coordinates U), ``/controller/voltage/commanded``
and ``/controller/voltage/sent`` (V, before and after the clamp), ``/controller/window``,
``/controller/timing/lateness_us``, ``/controller/timing/compute_us``.
"""
from __future__ import annotations

import threading
import uuid
from pathlib import Path

import numpy as np

PATHS = {
    "sensors": "controller/sensors",
    "modal": "controller/modal/estimated",
    "v_cmd": "controller/voltage/commanded",
    "v_sent": "controller/voltage/sent",
    "window": "controller/window",
    "late": "controller/timing/lateness_us",
    "compute": "controller/timing/compute_us",
}


def blueprint(n_modes: int):
    """A layout that opens on the useful plots: sensors, voltages, modal coordinates, timing,
    and the emulator's ground truth when it shares the recording."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/controller/sensors", name="sensor readings"),
                rrb.TimeSeriesView(origin="/plant", name="ground truth (emulator)"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/controller/voltage", name="voltages (commanded, sent)"),
                rrb.TimeSeriesView(origin="/controller/modal", name=f"estimated modal coordinates ({n_modes})"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/controller/timing", name="loop timing (us)"),
                rrb.TimeSeriesView(origin="/controller/window", name="time-sharing window"),
            ),
        ),
        collapse_panels=True,
    )


class RingLog:
    """Ring buffer of loop rows plus the thread that ships them to rerun."""

    def __init__(self, n_inputs: int, n_states: int, n_outputs: int, *, rrd: str | Path | None = None,
                 recording_id: str | None = None, spawn: bool = False, capacity: int = 1 << 16,
                 period: float = 0.1, sensor_names: list[str] | None = None, output_names: list[str] | None = None):
        import rerun as rr

        self.rr = rr
        self.n_modes = n_states // 2
        self.recording_id = recording_id or str(uuid.uuid4())
        self.rec = rr.RecordingStream("piezohil", recording_id=self.recording_id)
        bp = blueprint(self.n_modes)
        if rrd:
            self.rec.save(str(rrd), default_blueprint=bp)
        elif spawn:
            self.rec.spawn(default_blueprint=bp)
        self.cap = capacity
        self.t_us = np.zeros(capacity, np.int64)
        self.sensors = np.zeros((capacity, n_inputs))
        self.modal = np.zeros((capacity, self.n_modes))
        self.v_cmd = np.zeros((capacity, n_outputs))
        self.v_sent = np.zeros((capacity, n_outputs))
        self.window = np.zeros((capacity, 1))
        self.late = np.zeros((capacity, 1))
        self.compute = np.zeros((capacity, 1))
        self.written = 0  # rows written (monotonic); only the loop writes it
        self.sent = 0  # rows sent; only the sender writes it
        self.dropped = 0
        self._wrap_base = 0  # device-time unwrapping of the u32 microsecond clock
        self._last_us = None
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rerun-log", daemon=True)
        names = {
            PATHS["sensors"]: sensor_names or [f"input {i + 1}" for i in range(n_inputs)],
            PATHS["modal"]: [f"U{i + 1}" for i in range(self.n_modes)],
            PATHS["v_cmd"]: output_names or [f"output {j + 1}" for j in range(n_outputs)],
            PATHS["v_sent"]: output_names or [f"output {j + 1}" for j in range(n_outputs)],
            PATHS["window"]: ["window"],
            PATHS["late"]: ["lateness"],
            PATHS["compute"]: ["compute"],
        }
        for path, ns in names.items():
            rr.log(path, rr.SeriesLines(names=ns), static=True, recording=self.rec)
        # The sender thread competes with the loop for the GIL; a short switch interval (the default
        # is 5 ms) bounds how long it can hold the loop off.
        import sys

        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._old_switch, 1e-4))
        self._thread.start()

    def row(self, device_time_us: int, readings, x, v_cmd, v_sent, window: int, late_ns: int,
            compute_ns: int) -> None:
        """One loop row (called from the loop: array stores only)."""
        # Unwrap the amplifier's u32 microsecond clock.
        if self._last_us is not None and device_time_us < self._last_us - (1 << 31):
            self._wrap_base += 1 << 32
        self._last_us = device_time_us
        i = self.written % self.cap
        self.t_us[i] = self._wrap_base + device_time_us
        self.sensors[i] = readings
        self.modal[i] = x[: self.n_modes]
        self.v_cmd[i] = v_cmd
        self.v_sent[i] = v_sent
        self.window[i, 0] = window + 1
        self.late[i, 0] = late_ns * 1e-3
        self.compute[i, 0] = compute_ns * 1e-3
        self.written += 1

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._ship()
        self._ship()

    def _ship(self) -> None:
        w = self.written
        r = self.sent
        if w - r > self.cap:  # lapped: the oldest rows are gone
            self.dropped += w - r - self.cap
            r = w - self.cap
        if w == r:
            return
        idx = np.arange(r, w) % self.cap
        rr, rec = self.rr, self.rec
        t = rr.TimeColumn("t", duration=self.t_us[idx] * 1e-6)
        for key in ("sensors", "modal", "v_cmd", "v_sent", "window", "late", "compute"):
            rr.send_columns(PATHS[key], indexes=[t], columns=rr.Scalars.columns(scalars=getattr(self, key)[idx]),
                            recording=rec)
        self.sent = w

    def close(self, timeout: float = 10.0) -> dict:
        """Stop the sender, ship the rest, flush; returns counts."""
        import sys

        self._stop.set()
        self._thread.join(timeout)
        sys.setswitchinterval(self._old_switch)
        try:
            self.rec.flush(timeout_sec=timeout)
        except TypeError:  # older signature
            self.rec.flush()
        return {"rows": self.written, "sent": self.sent, "dropped": self.dropped}
