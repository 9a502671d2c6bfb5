"""The amplifier a rig describes, as the wire carries it: ONE function for the emulator's handshake,
the DBC of the rig (``piezohil dbc RIG``) and the design file's expectation, so they cannot differ.

Output ``full_scale`` [V] is the int16 scaling of SETPOINT channels (``[emulator]
output_full_scale``, default 1.25 x the clamp: a beyond-limit setpoint must be representable to be
rejected), ``limit`` the clamp [V] (the material's, capped by ``[limits] voltage``); input full
scales [m/m or m] are the sensors'; all float32 as the handshake carries them. The watchdog and
heartbeat periods travel as whole milliseconds.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np



def _f32(x: float) -> float:
    return float(np.float32(x))


def _ms(seconds: float, what: str) -> int:
    ms = math.floor(seconds * 1000.0 + 0.5)  # half away from zero (seconds > 0)
    if not 1 <= ms <= 65535:
        raise ValueError(f"{what} must be 0.001..65.535 s to travel as whole ms, got {seconds:g} s")
    return ms


@dataclass(frozen=True)
class AmplifierSpec:
    """What the amplifier reports in its handshake, plus the names a DBC gives its channels.

    clamp / output_full_scale [V] per output; input_kinds ("strain"/"displacement") and
    input_full_scale [SI] per input; rate_hz, node_id, watchdog_ms, heartbeat_ms;
    output_names / input_names: what each channel is on the rig."""

    clamp: tuple[float, ...]
    output_full_scale: tuple[float, ...]
    input_kinds: tuple[str, ...]
    input_full_scale: tuple[float, ...]
    rate_hz: int
    node_id: int
    watchdog_ms: int
    heartbeat_ms: int
    output_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    def handshake(self, session: int = 1, seq: int = 0):
        """The :class:`~firmware_protocol.messages.Handshake` of this amplifier."""
        from firmware_protocol.messages import Handshake, SENSOR_KINDS, InputChannel, OutputChannel

        return Handshake(
            tuple(OutputChannel(f, c) for f, c in zip(self.output_full_scale, self.clamp)),
            tuple(InputChannel(SENSOR_KINDS[k], fs) for k, fs in zip(self.input_kinds, self.input_full_scale)),
            rate_hz=self.rate_hz, node_id=self.node_id, seq=seq & 0xFF, session=session,
            watchdog_ms=self.watchdog_ms, heartbeat_ms=self.heartbeat_ms)

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "AmplifierSpec":
        """From :meth:`as_dict` (e.g. a design file's ``meta["amplifier"]``); ValueError if malformed."""
        try:
            return cls(tuple(float(x) for x in d["clamp"]), tuple(float(x) for x in d["output_full_scale"]),
                       tuple(str(x) for x in d["input_kinds"]), tuple(float(x) for x in d["input_full_scale"]),
                       int(d["rate_hz"]), int(d["node_id"]), int(d["watchdog_ms"]), int(d["heartbeat_ms"]),
                       tuple(d.get("output_names", ())), tuple(d.get("input_names", ())))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed amplifier description: {exc}") from None


def sensor_name(s) -> str:
    """'strain on element 2 (bottom surface)' or 'displacement at node 4'."""
    if s.kind == "strain":
        return f"strain on element {s.element} ({s.surface} surface)"
    return f"displacement at node {s.node}"


def describe(rig, rate: float = 0.0, config=None, beam=None) -> AmplifierSpec:
    """The amplifier of ``rig`` sampling at ``rate`` [Hz] (0: ``[emulator] rate``, else the control
    rate); ``beam``: the rig's built :class:`~plant_emulator.model.beam.BeamModel` when the caller has one
    (else it is built here). ValueError on a rate, watchdog or full scale the wire cannot carry."""
    from plant_emulator.model.beam import build as build_beam, voltage_clamp

    cfg = config or rig.emulator_config
    rate = rate or cfg.rate or rig.control.rate
    if not (rate > 0 and float(rate).is_integer() and rate <= 65535):
        raise ValueError(f"the amplifier's rate must be a whole number of Hz in 1..65535, got {rate}")
    clamp = tuple(float(v) for v in voltage_clamp((beam or build_beam(rig.beam)).material_clamp, rig.limits.voltage))
    fs = cfg.output_full_scale
    out_fs = tuple(_f32(fs if fs > 0 else 1.25 * c) for c in clamp)
    for c, f in zip(clamp, out_fs):
        if f <= c:
            raise ValueError(f"output_full_scale {f} V must exceed the clamp {c} V "
                             "(beyond-limit setpoints must be representable to be rejected)")
    acts = tuple(f"{a.material.name} actuator on element {a.element}" for a in rig.beam.actuators)
    return AmplifierSpec(
        clamp=clamp, output_full_scale=out_fs,
        input_kinds=tuple(s.kind for s in rig.sensors),
        input_full_scale=tuple(_f32(s.full_scale) for s in rig.sensors),
        rate_hz=int(rate), node_id=rig.link.node_id,
        watchdog_ms=_ms(rig.link.watchdog, "[link] watchdog"),
        heartbeat_ms=_ms(1.0 / cfg.heartbeat, "the [emulator] heartbeat period"),
        output_names=acts, input_names=tuple(sensor_name(s) for s in rig.sensors))
