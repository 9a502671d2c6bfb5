"""``piezohil amp status|clear|arm|disarm|estop --link URL [--json]``: the amplifier's state and
faults, and the commands a bench engineer needs between runs, without a design.

Each action speaks first (a STATUS_CTRL heartbeat: the amplifier streams nothing until the
controller talks), asks for the handshake (its session and channels), then acts and prints the
STATUS_AMP that follows. ``clear`` releases a FAULT; an ESTOP latch needs ``clear --estop``, the
deliberate step of the protocol (the release key). ``arm`` arms with 0 V held: the watchdog faults
it after its period unless a controller takes over, so it is for checking the arming path only.

Exit codes: 0 when the amplifier ends in the state asked for (``status``: when it answered), 3
when it refused or reports a fault, 2 on a usage or link error or no answer.
"""
from __future__ import annotations

import json
import sys
import time

from firmware_protocol.layout import MAX_NODE

ACTIONS = ("status", "clear", "arm", "disarm", "estop")


def register(sub) -> None:
    p = sub.add_parser("amp", help="the amplifier's state and faults; clear, arm, disarm, e-stop it",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("--link", required=True, metavar="URL", help="link URL (serial:///dev/pts/N, can://...)")
    p.add_argument("--node", type=int, default=1, help=f"amplifier node id 0..{MAX_NODE} (default 1)")
    p.add_argument("--estop", action="store_true",
                   help="with clear: release an ESTOP latch (sends the release key; do it deliberately)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="answer timeout (default 2 s)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def _report(status, hs, action: str, ok: bool, note: str = "") -> dict:
    from firmware_protocol.messages import fault_names

    out = {"action": action, "ok": ok, "state": status.state.name if status else None,
           "faults": fault_names(status.faults) if status else [], "faults_raw": status.faults if status else None,
           "session": status.session if status else None, "version": status.version if status else None,
           "rx_ok": status.rx_ok if status else None, "rx_bad": status.rx_bad if status else None,
           "rejected": status.rejected if status else None}
    if hs is not None:
        out["handshake"] = {"version": hs.version, "node_id": hs.node_id, "rate_hz": hs.rate_hz,
                            "watchdog_ms": hs.watchdog_ms, "heartbeat_ms": hs.heartbeat_ms,
                            "outputs": [{"full_scale_v": o.full_scale, "limit_v": o.limit} for o in hs.outputs],
                            "inputs": [{"kind": i.kind.name.lower(), "full_scale": i.full_scale} for i in hs.inputs]}
    if note:
        out["note"] = note
    return out


class _Client:
    """Just enough of a controller: heartbeat, handshake, newest status, commands."""

    def __init__(self, link, timeout: float):
        self.link, self.timeout = link, timeout
        self.status = None
        self.hb = 0

    def pump(self, seconds: float, until=lambda m: False):
        from firmware_protocol.messages import Status

        end = time.monotonic() + seconds
        nxt = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= nxt:
                self.heartbeat()
                nxt = time.monotonic() + 0.1
            m = self.link.recv(0.02)
            if type(m) is Status:
                self.status = m
            if m is not None and until(m):
                return m
        return None

    def heartbeat(self) -> None:
        from firmware_protocol.messages import State, Status

        self.hb = (self.hb + 1) & 0xFF
        self.link.send(Status(self.hb, State.IDLE, 0, session=self.status.session if self.status else 0))

    def handshake(self):
        from firmware_protocol.messages import Command, CommandCode, Handshake

        self.heartbeat()
        self.link.send(Command(CommandCode.REQUEST_HANDSHAKE))
        return self.pump(self.timeout, lambda m: type(m) is Handshake)

    def command(self, code, key: int = 0):
        """Send ``code`` in the amplifier's session; the first STATUS_AMP after it."""
        from firmware_protocol.messages import Command, Status

        if self.status is None:
            self.pump(self.timeout, lambda m: type(m) is Status)
        session = self.status.session if self.status else 0
        self.status = None
        self.link.send(Command(code, session=session, key=key))
        return self.pump(self.timeout, lambda m: type(m) is Status)


def run(args) -> int:
    from controller.cli import UsageError
    from controller.commands.linkopen import open_cli_link
    from firmware_protocol.layout import ESTOP_RELEASE_KEY
    from firmware_protocol.messages import PROTOCOL_VERSION, CommandCode, State, Status

    if not 0 <= args.node <= MAX_NODE:
        raise UsageError(f"--node must be 0..{MAX_NODE}")
    if args.estop and args.action != "clear":
        raise UsageError("--estop goes with clear (it releases an ESTOP latch)")
    if args.timeout <= 0:
        raise UsageError("--timeout must be positive")
    if args.link in ("pty", "auto"):
        raise UsageError("give the amplifier's link: serial:///dev/pts/N (an emulator's pty), can://...")
    link = open_cli_link(args.link, "controller", args.node)
    try:
        c = _Client(link, args.timeout)
        hs = c.handshake()
        if hs is None:
            raise UsageError(f"no handshake from an amplifier (node {args.node}) within {args.timeout:g} s on {args.link}")
        if hs.version != PROTOCOL_VERSION:
            raise UsageError(f"the amplifier speaks protocol version {hs.version}, piezohil version {PROTOCOL_VERSION}")
        if c.status is None:
            c.pump(args.timeout, lambda m: type(m) is Status)
        before = c.status
        note = ""
        if args.action == "status":
            st, ok = c.status, c.status is not None
            if st is not None and st.state in (State.FAULT, State.ESTOP):
                from controller.runtime.loop import fault_advice

                note = fault_advice(st.state, st.faults, args.link)
        elif args.action == "clear":
            st = c.command(CommandCode.CLEAR_FAULT, ESTOP_RELEASE_KEY if args.estop else 0)
            ok = st is not None and st.state == State.IDLE
            if st is not None and st.state == State.ESTOP and not args.estop:
                note = "an ESTOP latch is released only deliberately: `piezohil amp clear --estop`"
        elif args.action == "arm":
            st = c.command(CommandCode.ARM)
            ok = st is not None and st.state == State.ARMED
            note = ("armed at 0 V; the watchdog faults it unless a controller sends setpoints"
                    if ok else "ARM is refused in FAULT and ESTOP: clear first")
        elif args.action == "disarm":
            st = c.command(CommandCode.DISARM)
            ok = st is not None and st.state != State.ARMED
        else:
            st = c.command(CommandCode.ESTOP)
            ok = st is not None and st.state == State.ESTOP
        if st is None:
            raise UsageError(f"the amplifier did not answer {args.action} within {args.timeout:g} s "
                             f"(last state {before.state.name if before else 'unknown'})")
    finally:
        link.close()
    out = _report(st, hs, args.action, ok, note)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"amplifier {out['state']} (faults: {', '.join(out['faults']) or 'none'}; session {out['session']}, "
              f"protocol v{out['version']}; rx_ok {out['rx_ok']}, rx_bad {out['rx_bad']}, rejected {out['rejected']})")
        if note:
            print(f"  {note}", file=sys.stderr if not ok else sys.stdout)
    if args.action == "status":
        return 3 if st.state in (State.FAULT, State.ESTOP) else 0
    return 0 if ok else 3
