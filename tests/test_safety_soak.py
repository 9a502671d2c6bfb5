"""A short soak in CI: ``tools/soak`` for 20 s in a child process (the controller runs in it, the
emulator in a second process, over a pty) under the default fault mix on both sides, controller-side
link deaths every ~8 s (restarts) and an excitation every 2 s. Asserts the safety claims only: nothing
above the clamp was sent or applied, the amplifier ended at 0 V and not armed, no crash or traceback
anywhere. (Beam stability is reported, not asserted: on a loaded 2-core VM late setpoints add a sample
of delay, which this design does not tolerate; see docs/RELIABILITY.md.)
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_short_soak_stays_within_the_clamp_and_ends_at_0v(tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "soak"), "--duration", "20", "--die-every", "8",
                        "--quiet", "--json", str(out)], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert r.returncode in (0, 1), r.stderr  # 2 would be a set-up error
    assert "Traceback" not in r.stderr, r.stderr
    rep = json.loads(out.read_text())
    assert rep["crash"] is None and not rep["emulator_stderr_traceback"] and rep["emulator_exit_code"] == 0
    assert rep["cycles"] > 0 and rep["sessions"] >= 1
    clamp = rep["clamp_v"]
    assert rep["max_sent_v"] <= clamp and rep["max_applied_v"] <= clamp
    # The emulator rejects beyond-limit setpoints; none should even be offered (the controller clamps).
    assert rep["setpoints_rejected"]["beyond_limit"] == 0 and rep["setpoints_rejected"]["not_finite"] == 0
    assert rep["final_amplifier_state"] in ("IDLE", "FAULT") and rep["emulator_end_state"] in ("IDLE", "FAULT")
    last = rep["final_trace_event"]
    assert last["v"] == 0.0 and last["state"] != "ARMED"
    assert rep["injected_emulator_side"]["frames"] > 0 and rep["injected_controller_side"]["frames"] > 0
    print(f"\nSOAK 20 s: {rep['sessions']} sessions, {rep['cycles']} cycles, missed {rep['missed_fraction']:.1%}, "
          f"max sent {rep['max_sent_v']:.0f} V / applied {rep['max_applied_v']:.0f} V of {clamp:.0f} V, "
          f"watchdog trips {rep['watchdog_trips']}, stable windows {rep['stability']['decayed']}/"
          f"{rep['stability']['judged']}, final stop to 0 V {rep['final_stop_to_0v_s']}")
