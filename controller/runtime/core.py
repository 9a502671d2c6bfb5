"""The runtime's update step (observer, law, clamp) as one call, in C where the compiled core was
built by the install (``controller.runtime._core``, from ``controller/runtime/_core.c``), else in numpy.

The Python version is the reference: it is :meth:`controller.runtime.loop.Controller.update`'s
arithmetic (the fused measurement update and prediction ``x+ = [A - ALC, AL, B] [x, y, v]``,
``v = -K[w] x+``) followed by :func:`controller.runtime.loop.clamp` (``+-limit`` [V], NaN to 0 V); the
tests hold the C one to it. ``BACKEND`` says which one runs and, if Python, why.
"""
from __future__ import annotations

import numpy as np

#: The C interface this module calls (``_core.API``): a build from an older source is not used.
API = 2

try:
    from controller.runtime import _core  # type: ignore[attr-defined]

    BACKEND = "c"
    if getattr(_core, "API", 1) != API:
        BACKEND = (f"python (compiled core not available: {_core.__file__} is an older build, API "
                   f"{getattr(_core, 'API', 1)} not {API}; rebuild it)")
        _core = None
except ImportError as exc:  # not built (no compiler at install time): the numpy path
    _core = None
    BACKEND = f"python (compiled core not available: {exc})"


class UpdateCore:
    """The update step of design ``d`` on its own state ``z = [x, y, v_held]``. ``use_c``:
    None picks the compiled core when built; False forces the numpy reference."""

    def __init__(self, d, use_c: bool | None = None):
        S, p, m = d.n_states, d.n_inputs, d.n_outputs
        AL = d.A @ d.L
        self.M = np.ascontiguousarray(np.hstack([d.A - AL @ d.C, AL, d.B]), dtype=float)
        self.K = [np.ascontiguousarray(k, dtype=float) for k in d.K]
        # A copy: the runtime lowers it to the amplifier's limit, which must not change the design.
        self.limit = np.array(d.clamp, dtype=float)
        self.z = np.zeros(S + p + m)
        self.v_raw = np.zeros(m)
        self.v_out = np.zeros(m)
        self.S, self.p = S, p
        self.c = (_core is not None) if use_c is None else bool(use_c)
        if self.c and _core is None:
            raise RuntimeError(BACKEND)

    @property
    def x(self) -> np.ndarray:
        """The predicted state for the next sample instant (a view)."""
        return self.z[: self.S]

    def step(self, readings, v_held, window: int) -> bool:
        """One sample: ``readings`` (p,), the voltage ``v_held`` (m,) held over the sample just
        taken, the law's ``window``. Leaves ``x``, ``v_raw`` and ``v_out``; returns whether the
        clamp acted."""
        z, S, p = self.z, self.S, self.p
        if self.c:  # the C side writes readings and v_held into z
            return _core.step(self.M, z, self.K[window], self.limit, self.v_raw, self.v_out, readings, v_held)
        z[S:S + p] = readings
        z[S + p:] = v_held
        x = self.M @ z
        z[:S] = x
        np.negative(self.K[window] @ x, out=self.v_raw)
        over = False
        for a, (v, lim) in enumerate(zip(self.v_raw, self.limit)):
            if not -lim <= v <= lim:  # also NaN
                over = True
                v = 0.0 if v != v else (lim if v > 0 else -lim)
            self.v_out[a] = v
        return over
