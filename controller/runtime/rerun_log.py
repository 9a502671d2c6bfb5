"""rerun logging of the runtime loop, off the loop.

The loop calls :meth:`RingLog.row` (a few array stores, no allocation, no rerun call); a sender
thread takes whole batches every ``period`` seconds and sends them with ``rr.send_columns`` on the
timeline ``t`` (device time of the sample, seconds), which the emulator's ground truth shares.
If the sender falls a whole ring behind, the oldest rows are overwritten and counted as dropped.

What a user reads (the README lists it): entities carry their unit in the name and are grouped by
quantity, so each view has one unit on its y axis:
``/controller/sensors/strain_ue`` (microstrain), ``/controller/sensors/displacement_um`` (um),
``/controller/modal/q`` and ``/controller/modal/qdot`` (the observer's estimate of the modal
coordinates [sqrt(kg) m] and their rates [sqrt(kg) m/s], series "q1 estimated", "q1' estimated"),
``/controller/voltage/commanded`` and ``/controller/voltage/sent`` (V, before and after the clamp,
series "commanded (el. 1)", "sent (el. 1)"), ``/controller/window``,
``/controller/timing/lateness_us``, ``/controller/timing/compute_us``, ``/controller/timing/period_us``
(the deadline: one period), and ``/events`` (a text log: arm, impulse, control on/off, clamp
onsets, gaps, faults). A gap in the rows (missed cycles) is marked with a rerun ``Clear`` one period
after the last row, which rerun's plots draw as a break, not a ramp.
"""
from __future__ import annotations

import threading
import uuid
from pathlib import Path

import numpy as np

PATHS = {
    "strain": "controller/sensors/strain_ue",
    "disp": "controller/sensors/displacement_um",
    "q": "controller/modal/q",
    "qd": "controller/modal/qdot",
    "v_cmd": "controller/voltage/commanded",
    "v_sent": "controller/voltage/sent",
    "window": "controller/window",
    "late": "controller/timing/lateness_us",
    "compute": "controller/timing/compute_us",
    "period": "controller/timing/period_us",
}
EVENTS = "events"
#: a step in device time above this many periods is a gap: two or more samples missing (a single
#: missing sample would be drawn across 0.4 ms at 5 kHz, invisibly; longer ones were drawn as ramps)
GAP_PERIODS = 2.5


def blueprint(n_modes: int = 0):
    """The layout: one unit per view, every time axis linked (the cursor sits at the same time in
    each), measured beside true, estimated beside true; events and the safety state at the bottom."""
    import rerun as rr
    import rerun.blueprint as rrb

    # One time axis: every view shows the same range, t = 0 to the cursor (which opens at the end).
    # LinkToGlobal left each view auto-fitted to its own data until the user zooms (rendered: the
    # controller's views began 1.3 s after the plant's), and ignores view_range: so a fixed range.
    def axis():
        return rrb.TimeAxis(link="Independent", view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0), end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0)))

    def ts(name, contents):
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=axis(),
                                  plot_legend=rrb.PlotLegend(visible=True))

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                ts("tip deflection: measured vs true [um]",
                   ["/controller/sensors/displacement_um", "/plant/deflection_um"]),
                ts("strain [microstrain]", ["/controller/sensors/strain_ue"]),
            ),
            rrb.Horizontal(
                ts("voltage: commanded / sent / applied [V]",
                   ["/controller/voltage/commanded", "/controller/voltage/sent", "/plant/voltage/applied"]),
                ts("external load [N]", ["/plant/excitation/force_n"]),
            ),
            rrb.Horizontal(
                ts("modal q: estimated vs true [sqrt(kg) m]", ["/controller/modal/q", "/plant/modal/q"]),
                ts("modal q': estimated vs true [sqrt(kg) m/s]", ["/controller/modal/qdot", "/plant/modal/qdot"]),
            ),
            rrb.Horizontal(
                ts("loop timing [us] (deadline: one period)", ["/controller/timing/**"]),
                ts("time-sharing window", ["/controller/window"]),
            ),
            rrb.Horizontal(
                rrb.StateTimelineView(name="amplifier safety state", origin="/", contents=["/plant/safety/state"],
                                      time_view=axis()),
                rrb.TextLogView(name="events", origin="/events"),
            ),
            row_shares=[3, 2, 2, 2, 1],
        ),
        # Open at the end of the recording: every view shows the whole run (playing from t = 0
        # showed the empty seconds before the first impulse).
        rrb.TimePanel(timeline="t", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


ORANGE, RED, BLUE, GREY = [255, 140, 0], [220, 30, 30], [40, 110, 220], [150, 150, 150]
_TAB10 = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
          [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]


def mode_colours(n: int, light: bool = False) -> list[list[int]]:
    """Mode k's colour, the same for its estimate and (lighter) its truth, so pairs read as pairs."""
    out = [_TAB10[k % 10] for k in range(n)]
    return [[(c + 2 * 255) // 3 for c in rgb] for rgb in out] if light else out


def _sensor_label(kind: str, place) -> str:
    return f"strain el. {place}" if kind == "strain" else f"measured y node {place}"


class RingLog:
    """Ring buffer of loop rows plus the thread that ships them to rerun.

    ``sensor_kinds`` ("strain"/"displacement" per input) splits the readings by unit;
    ``sensor_names`` and ``output_names`` label the series (defaults from the kinds);
    ``period_s`` is the loop period (the deadline line and gap detection)."""

    def __init__(self, n_inputs: int, n_states: int, n_outputs: int, *, rrd: str | Path | None = None,
                 recording_id: str | None = None, spawn: bool = False, capacity: int = 1 << 16,
                 period: float = 0.1, sensor_names: list[str] | None = None, output_names: list[str] | None = None,
                 sensor_kinds: list[str] | None = None, period_s: float | None = None):
        import rerun as rr

        self.rr = rr
        self.n_modes = n_states // 2
        self.recording_id = recording_id or str(uuid.uuid4())
        self.rec = rr.RecordingStream("piezohil", recording_id=self.recording_id)
        self.sink = None  # what the recording goes to, for the summary
        self.note = None  # a one-line note (e.g. the viewer could not be spawned)
        bp = blueprint(self.n_modes)
        if rrd:
            self.rec.save(str(rrd), default_blueprint=bp)
            self.sink = str(rrd)
        elif spawn:
            self.sink = self._spawn_or_fallback(bp)
        self.cap = capacity
        self.period_s = period_s
        kinds = list(sensor_kinds or ["strain"] * n_inputs)
        self.i_strain = [i for i, k in enumerate(kinds) if k == "strain"]
        self.i_disp = [i for i, k in enumerate(kinds) if k != "strain"]
        # The loop stores references (a list store each, ~25 ns; the row's numpy stores cost ~10 us
        # in the loop); the sender turns whole batches into these arrays (_materialize).
        self._t = [0] * capacity
        self._rd = [None] * capacity
        self._x = [None] * capacity
        self._vc = [None] * capacity
        self._vs = [None] * capacity
        self._w = [0] * capacity
        self._late = [0] * capacity
        self._comp = [0] * capacity
        self._conv = 0  # rows turned into arrays
        self._conv_lock = threading.Lock()
        self._t_us = np.zeros(capacity, np.int64)
        self._sensors = np.zeros((capacity, n_inputs))
        self.modal = np.zeros((capacity, self.n_modes))
        self.modal_rate = np.zeros((capacity, self.n_modes))
        self.v_cmd = np.zeros((capacity, n_outputs))
        self._v_sent = np.zeros((capacity, n_outputs))
        self.window = np.zeros((capacity, 1))
        self.late = np.zeros((capacity, 1))
        self.compute = np.zeros((capacity, 1))
        self.written = 0  # rows written (monotonic); only the loop writes it
        self.sent = 0  # rows sent; only the sender writes it
        self.dropped = 0
        self.gaps = 0  # gaps marked
        self.error: str | None = None
        self._wrap_base = 0  # device-time unwrapping of the u32 microsecond clock
        self._last_us = None
        self._last_sent_t = None  # device time [s] of the last row shipped
        self._batch_t0 = None  # device time [s] of the first row of the latest batch shipped
        self._clamping = np.zeros(n_outputs, bool)
        self._events: list[tuple[float | None, str, str]] = []
        self._ev_lock = threading.Lock()
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rerun-log", daemon=True)
        sn = sensor_names or [_sensor_label(k, i + 1) for i, k in enumerate(kinds)]
        on = output_names or [f"output {j + 1}" for j in range(n_outputs)]
        MM, OFF, MAX = "MinMax", "Off", "Max"  # peaks drawn as they are; steps not averaged
        # Colours: what is compared in one view must not look alike (rendered: commanded, sent and
        # applied volts in three olive shades, one hiding the others).
        n, m = self.n_modes, n_outputs
        styles = {
            PATHS["strain"]: ([sn[i] for i in self.i_strain], MM, None),
            PATHS["disp"]: ([sn[i] for i in self.i_disp], MM, [ORANGE] * len(self.i_disp)),
            PATHS["q"]: ([f"q{i + 1} estimated" for i in range(n)], MM, mode_colours(n)),
            PATHS["qd"]: ([f"q{i + 1}' estimated" for i in range(n)], MM, mode_colours(n)),
            PATHS["v_cmd"]: ([f"commanded ({x})" for x in on], MM, [ORANGE] * m),
            PATHS["v_sent"]: ([f"sent ({x})" for x in on], MM, [RED] * m),
            PATHS["window"]: (["window"], OFF, None),
            PATHS["late"]: (["lateness"], MAX, [RED]),
            PATHS["compute"]: (["compute"], MAX, [BLUE]),
            PATHS["period"]: (["deadline (one period)"], OFF, [GREY]),
        }
        for path, (ns, agg, colours) in styles.items():
            if ns:
                rr.log(path, rr.SeriesLines(names=ns, aggregation_policy=agg, colors=colours), static=True,
                       recording=self.rec)
        # The sender thread competes with the loop for the GIL; a short switch interval (the default
        # is 5 ms) bounds how long it can hold the loop off.
        import sys

        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._old_switch, 1e-4))
        self._thread.start()

    @classmethod
    def for_design(cls, d, **kw) -> "RingLog":
        """A log labelled from a design's metadata (sensor kinds and places, actuator elements)."""
        kinds = d.sensor_kinds
        return cls(d.n_inputs, d.n_states, d.n_outputs, sensor_kinds=kinds,
                   sensor_names=[_sensor_label(k, p) for k, p in zip(kinds, d.sensor_places)],
                   output_names=[f"el. {e}" for e in d.actuator_elements], period_s=d.dt, **kw)

    def _spawn_or_fallback(self, bp) -> str:
        """Spawn a viewer; with no display (or no viewer) write ``piezohil-<id>.rrd`` instead."""
        import os

        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            try:
                self.rec.spawn(default_blueprint=bp)
                return "viewer"
            except Exception as exc:  # no viewer binary, cannot start: fall back below
                why = f"the viewer did not start ({type(exc).__name__})"
        else:
            why = "no display (DISPLAY/WAYLAND_DISPLAY unset)"
        path = Path(f"piezohil-{self.recording_id[:8]}.rrd").resolve()
        self.rec.save(str(path), default_blueprint=bp)
        self.note = f"--spawn-viewer: {why}; writing {path} instead (open it with `rerun {path}`)"
        return str(path)

    def row(self, device_time_us: int, readings, x, v_cmd, v_sent, window: int, late_ns: int,
            compute_ns: int) -> None:
        """One loop row (called from the loop: list stores only, no numpy, no rerun). ``readings``
        is kept as given (a sample's tuple); ``x``, ``v_cmd`` and ``v_sent`` are copied."""
        i = self.written % self.cap
        self._t[i] = device_time_us
        self._rd[i] = readings
        self._x[i] = x.copy()
        self._vc[i] = v_cmd.copy() if hasattr(v_cmd, "copy") else tuple(v_cmd)
        self._vs[i] = tuple(v_sent)
        self._w[i] = window
        self._late[i] = late_ns
        self._comp[i] = compute_ns
        self.written += 1

    def _materialize(self) -> int:
        """Turn the rows stored since the last call into the arrays, in whole batches (one numpy
        conversion per field and batch); returns the rows written up to which they are current."""
        with self._conv_lock:
            w, r, cap, n = self.written, self._conv, self.cap, self.n_modes
            if w - r > cap:  # lapped: the oldest are gone (counted by the sender as dropped)
                r = w - cap
            while r < w:
                a = r % cap
                b = min(cap, a + (w - r))
                sl = slice(a, b)
                t = np.fromiter(self._t[sl], np.int64, b - a)
                # Unwrap the amplifier's u32 microsecond clock: a step back by more than half its
                # range is a wrap.
                prev = np.empty_like(t)
                prev[0] = t[0] if self._last_us is None else self._last_us
                prev[1:] = t[:-1]
                wraps = np.cumsum(t < prev - (1 << 31))
                self._t_us[sl] = t + self._wrap_base + (wraps << 32)
                self._wrap_base += int(wraps[-1]) << 32
                self._last_us = int(t[-1])
                self._sensors[sl] = np.array(self._rd[sl], float)
                x = np.asarray(self._x[sl], float)
                self.modal[sl] = x[:, :n]
                self.modal_rate[sl] = x[:, n:2 * n]
                self.v_cmd[sl] = np.asarray(self._vc[sl], float)
                self._v_sent[sl] = np.asarray(self._vs[sl], float)
                self.window[sl, 0] = np.fromiter(self._w[sl], float, b - a) + 1
                self.late[sl, 0] = np.fromiter(self._late[sl], float, b - a) * 1e-3
                self.compute[sl, 0] = np.fromiter(self._comp[sl], float, b - a) * 1e-3
                for lst in (self._rd, self._x, self._vc, self._vs):  # release the references
                    lst[sl] = [None] * (b - a)
                r += b - a
            self._conv = w
            return w

    @property
    def t_us(self) -> np.ndarray:
        """Device time [us] of each row (unwrapped), by ring slot."""
        self._materialize()
        return self._t_us

    @property
    def sensors(self) -> np.ndarray:
        """Readings [SI] of each row, by ring slot."""
        self._materialize()
        return self._sensors

    @property
    def v_sent(self) -> np.ndarray:
        """Voltages sent [V] of each row, by ring slot."""
        self._materialize()
        return self._v_sent

    def event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """A text event at device time ``t`` [s] (default: the newest row's). Not for the loop."""
        if t is None and self.written:
            t = self.t_us[(self.written - 1) % self.cap] * 1e-6  # (materialises the rows so far)
        with self._ev_lock:
            self._events.append((t, text, level))

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._ship()
        self._ship()
        if self._events:  # events of a run without rows: date them at the start
            self._batch_t0 = self._batch_t0 or 0.0
            self._ship()

    def _ship(self) -> None:
        try:
            self._ship_rows()
            self._ship_events()
        except Exception as exc:  # a full disk or a closed viewer must not take the loop down
            self.error = self.error or f"{type(exc).__name__}: {exc}"

    def _ship_rows(self) -> None:
        w = self._materialize()
        r = self.sent
        if w - r > self.cap:  # lapped: the oldest rows are gone
            self.dropped += w - r - self.cap
            r = w - self.cap
        if w == r:
            return
        idx = np.arange(r, w) % self.cap
        rr, rec = self.rr, self.rec
        tt = self._t_us[idx] * 1e-6
        self._batch_t0 = float(tt[0])
        t = rr.TimeColumn("t", duration=tt)
        s = self._sensors[idx]
        cols = {
            PATHS["strain"]: s[:, self.i_strain] * 1e6,
            PATHS["disp"]: s[:, self.i_disp] * 1e6,
            PATHS["q"]: self.modal[idx],
            PATHS["qd"]: self.modal_rate[idx],
            PATHS["v_cmd"]: self.v_cmd[idx],
            PATHS["v_sent"]: self._v_sent[idx],
            PATHS["window"]: self.window[idx],
            PATHS["late"]: self.late[idx],
            PATHS["compute"]: self.compute[idx],
        }
        if self.period_s:
            cols[PATHS["period"]] = np.full((len(idx), 1), self.period_s * 1e6)
        for path, values in cols.items():
            if values.shape[1]:
                rr.send_columns(path, indexes=[t], columns=rr.Scalars.columns(scalars=values), recording=rec)
        self._mark(tt, idx)
        self.sent = w

    def _mark(self, tt: np.ndarray, idx: np.ndarray) -> None:
        """Gaps (a Clear one period after the last row before each) and clamp onsets (events)."""
        rr, rec = self.rr, self.rec
        if self.period_s:
            prev = np.concatenate([[self._last_sent_t if self._last_sent_t is not None else tt[0]], tt[:-1]])
            jump = np.flatnonzero(tt - prev > GAP_PERIODS * self.period_s)
            if jump.size:
                gap_t = prev[jump] + self.period_s
                clear = rr.TimeColumn("t", duration=gap_t)
                for path in PATHS.values():
                    rr.send_columns(path, indexes=[clear],
                                    columns=rr.Clear.columns(is_recursive=[False] * jump.size), recording=rec)
                self.gaps += int(jump.size)
        self._last_sent_t = float(tt[-1])
        clamped = np.abs(self.v_cmd[idx] - self._v_sent[idx]) > 1e-9
        for j in range(clamped.shape[1]):
            col = np.concatenate([[self._clamping[j]], clamped[:, j]])
            on = np.flatnonzero(~col[:-1] & col[1:])
            for k in on[:20]:  # a few per batch is enough to see where the clamp acted
                self.event(f"clamp acts on output {j + 1}: {self.v_cmd[idx[k], j]:.1f} V commanded, "
                           f"{self._v_sent[idx[k], j]:.1f} V sent", "WARN", float(tt[k]))
            self._clamping[j] = bool(col[-1])

    def _ship_events(self) -> None:
        with self._ev_lock:
            evs, self._events = self._events, []
        evs = [e for e in evs]
        if not evs:
            return
        if self._batch_t0 is None and any(t is None for t, _, _ in evs):
            with self._ev_lock:  # no row yet to date them by: keep them for the first batch
                self._events = evs + self._events
            return
        rr = self.rr
        times = [t if t is not None else self._batch_t0 for t, _, _ in evs]
        rr.send_columns(EVENTS, indexes=[rr.TimeColumn("t", duration=times)],
                        columns=rr.TextLog.columns(text=[e[1] for e in evs], level=[e[2] for e in evs]),
                        recording=self.rec)

    def close(self, timeout: float = 10.0) -> dict:
        """Stop the sender, ship the rest, flush; returns counts (and ``error`` if the sink failed:
        the run itself is unaffected)."""
        import sys

        self._stop.set()
        self._thread.join(timeout)
        sys.setswitchinterval(self._old_switch)
        try:
            try:
                self.rec.flush(timeout_sec=timeout)
            except TypeError:  # older signature
                self.rec.flush()
        except Exception as exc:
            self.error = self.error or f"{type(exc).__name__}: {exc}"
        out = {"rows": self.written, "sent": self.sent, "dropped": self.dropped, "gaps": self.gaps,
               "sink": self.sink}
        if self.error:
            out["error"] = self.error
        if self.note:
            out["note"] = self.note
        return out
