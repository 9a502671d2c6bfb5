"""Ground truth to rerun, never from the real-time loop.

The loop calls :meth:`Recorder.record` once per step: a few array copies into a preallocated
ring buffer, no allocation, no rerun call. A :class:`TruthLog` thread wakes every
``period`` s, takes the rows written since, and sends them as columns (``rr.send_columns``) on
the timeline ``t`` (duration: device time in seconds, the controller's timeline too).

Entities (all under ``/plant``; the unit is in the name where it is not SI-obvious):
- ``/plant/deflection_um``: true deflection at every rig node [um] ("true y node 1".. "true y node
  N"; only the nodes with a displacement sensor, and the load's node, are visible by default)
- ``/plant/modal/q``, ``/plant/modal/qdot``: truth-model modal coordinates and their rates, the
  lowest ``log_modes`` modes [sqrt(kg) m, sqrt(kg) m/s], series "q1 true", "q1' true" (the truth
  model's modes: with a refined or perturbed truth they are not exactly the design model's)
- ``/plant/voltage/applied``: amplifier output per actuator [V] ("applied (el. E)")
- ``/plant/excitation/force_n``: total external force on the beam [N]
- ``/plant/safety/state``: amplifier state as a state timeline (IDLE, ARMED, FAULT, ESTOP), one
  entry per change

Every served step is logged (full rate); runs of two or more steps the loop skipped are marked as gaps (a rerun
``Clear`` one step after the last row), which the plots draw as breaks, not ramps.

Share a recording with the controller by giving both the same ``recording_id`` (application
id "piezohil"); each process writes its own sink (``.rrd`` file or a viewer over gRPC) and
``rerun rrd merge`` joins the files.
"""
from __future__ import annotations

import threading

import numpy as np

APP_ID = "piezohil"
RING = 1 << 15  #: rows (6.5 s at 5 kHz): the sender has that long to catch up


ENTITIES = ["/plant/deflection_um", "/plant/modal/q", "/plant/modal/qdot", "/plant/voltage/applied",
            "/plant/excitation/force_n", "/plant/safety/state"]


#: matplotlib's tab10, the controller's mode colours (controller.runtime.rerun_log.mode_colours)
TAB10 = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
         [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]


class Recorder:
    """The loop's side: a ring of ``RING`` rows of the emulator's state after each step."""

    def __init__(self, n_modes: int, n_log_modes: int, m: int, ring: int = RING):
        self.ring = ring
        self.n_log = n_log_modes
        self.t = np.zeros(ring)
        self.q = np.zeros((ring, n_modes))  # all modes: y needs them all
        self.qd = np.zeros((ring, n_log_modes))
        self.volts = np.zeros((ring, m))
        self.force = np.zeros(ring)
        self.state = np.zeros(ring)
        self.written = 0  # rows ever written; bumped after a row is complete

    def record(self, emu) -> None:
        i = self.written % self.ring
        st = emu.stepper
        self.t[i] = emu.k * emu.dt
        self.q[i] = st.q
        self.qd[i] = st.qd[: self.n_log]
        self.volts[i] = emu.volts
        self.force[i] = emu.force_total
        self.state[i] = emu.safety.state
        self.written += 1


class TruthLog:
    """Sends a :class:`Recorder`'s rows to rerun from its own thread. ``rrd``: file to write;
    else with ``recording_id`` only, stream to a viewer at ``url`` (rerun's default if None)."""

    def __init__(self, emu, rrd: str | None = None, recording_id: str | None = None,
                 url: str | None = None, period: float = 0.1, log_modes: int | None = None):
        import rerun as rr

        self.rr = rr
        self.emu = emu
        n = emu.truth.n_modes
        self.n_log = min(n, log_modes if log_modes is not None else emu.options.log_modes)
        self.recorder = Recorder(n, self.n_log, emu.m)
        self.Y = emu.truth.Y  # (n_nodes, n)
        self.period = period
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        if rrd:
            self.rec.save(rrd)
        else:
            self.rec.connect_grpc(url) if url else self.rec.connect_grpc()
        self.rrd, self.url = rrd, url
        self.sent_rows = 0
        self.dropped_rows = 0
        self.batches = 0
        self.error: str | None = None
        self.gaps = 0
        self._last_t: float | None = None
        self._last_state: float | None = None
        self._read = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-log", daemon=True)
        self._styles()

    def _styles(self) -> None:
        rr, rec = self.rr, self.rec
        nodes = self.Y.shape[0]
        rig = self.emu.rig
        shown = {s.node for s in rig.sensors if s.kind == "displacement"} | {rig.excitation_node}
        rr.log("/plant/deflection_um", rr.SeriesLines(names=[f"true y node {k}" for k in range(1, nodes + 1)],
                                                      visible_series=[k in shown for k in range(1, nodes + 1)],
                                                      aggregation_policy="MinMax"),
               static=True, recording=rec)
        # Mode k's colour as the controller's estimate, lighter (see controller.runtime.rerun_log).
        light = [[(c + 2 * 255) // 3 for c in TAB10[k % 10]] for k in range(self.n_log)]
        rr.log("/plant/modal/q", rr.SeriesLines(names=[f"q{k} true" for k in range(1, self.n_log + 1)],
                                                aggregation_policy="MinMax", colors=light), static=True, recording=rec)
        rr.log("/plant/modal/qdot", rr.SeriesLines(names=[f"q{k}' true" for k in range(1, self.n_log + 1)],
                                                   aggregation_policy="MinMax", colors=light), static=True,
               recording=rec)
        rr.log("/plant/voltage/applied", rr.SeriesLines(names=[f"applied (el. {a.element})" for a in
                                                               rig.beam.actuators], aggregation_policy="MinMax",
                                                        colors=[[40, 40, 40]] * len(rig.beam.actuators)),
               static=True, recording=rec)
        rr.log("/plant/excitation/force_n", rr.SeriesLines(names=["force on the beam"], aggregation_policy="MinMax"),
               static=True, recording=rec)
        rr.log("/plant/safety/state", rr.StateConfiguration(
            values=["IDLE", "ARMED", "FAULT", "ESTOP"],
            colors=np.array([0x9E9E9EFF, 0x4CAF50FF, 0xEF5350FF, 0xB71C1CFF], np.uint32)), static=True, recording=rec)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._send()

    def _send(self) -> None:
        rec = self.recorder
        w = rec.written  # rows below w are complete
        r = self._read
        if w - r > rec.ring:  # the loop lapped us: those rows are gone
            self.dropped_rows += w - r - rec.ring
            r = w - rec.ring
        if w <= r:
            return
        idx = np.arange(r, w) % rec.ring
        t = rec.t[idx]
        rr = self.rr
        cols = {
            "/plant/deflection_um": (rec.q[idx] @ self.Y.T) * 1e6,
            "/plant/modal/q": rec.q[idx, : self.n_log],
            "/plant/modal/qdot": rec.qd[idx],
            "/plant/voltage/applied": rec.volts[idx],
            "/plant/excitation/force_n": rec.force[idx, None],
        }
        state = rec.state[idx].copy()
        # Rows may have been overwritten while we copied: keep only those still valid.
        lost = rec.written - rec.ring - r
        if lost > 0:
            keep = slice(lost, None)
            t = t[keep]
            cols = {k: v[keep] for k, v in cols.items()}
            state = state[keep]
            self.dropped_rows += lost
        try:
            if len(t):
                index = [rr.TimeColumn("t", duration=t)]
                for path, values in cols.items():
                    rr.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values),
                                    recording=self.rec)
                self._marks(t, state, list(cols))
        except Exception as exc:  # logging must never take the emulator down (a full disk, a closed viewer)
            self.error = self.error or f"{type(exc).__name__}: {exc}"
        self.sent_rows += len(t)
        self.batches += 1
        self._read = w

    def _marks(self, t: np.ndarray, state: np.ndarray, paths: list[str]) -> None:
        """Gaps (skipped steps) as Clears, and the safety state where it changes."""
        from firmware_protocol.messages import State

        names = {int(x): x.name for x in State}

        rr, dt = self.rr, self.emu.dt
        prev_t = np.concatenate([[self._last_t if self._last_t is not None else t[0]], t[:-1]])
        jump = np.flatnonzero(t - prev_t > 2.5 * dt)  # two or more steps missing (as the controller's log)
        if jump.size:
            gap = rr.TimeColumn("t", duration=prev_t[jump] + dt)
            for path in paths:
                rr.send_columns(path, indexes=[gap], columns=rr.Clear.columns(is_recursive=[False] * jump.size),
                                recording=self.rec)
            self.gaps += int(jump.size)
        prev_s = np.concatenate([[self._last_state if self._last_state is not None else np.nan], state[:-1]])
        ch = np.flatnonzero(state != prev_s)
        if ch.size:
            rr.send_columns("/plant/safety/state", indexes=[rr.TimeColumn("t", duration=t[ch])],
                            columns=rr.StateChange.columns(state=[names.get(int(s), str(s)) for s in state[ch]]),
                            recording=self.rec)
        self._last_t, self._last_state = float(t[-1]), float(state[-1])

    def close(self) -> dict:
        """Send what is left, flush the sink; returns what was logged."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        self._send()
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:
            self.error = self.error or f"{type(exc).__name__}: {exc}"
        out = {"rrd": self.rrd, "recording_id": str(self.rec.get_recording_id()), "rows": self.sent_rows,
               "dropped_rows": self.dropped_rows, "batches": self.batches, "gaps": self.gaps,
               "entities": ENTITIES}
        if self.error:
            out["error"] = self.error
        return out
