"""The wire between controller and amplifier: messages, codecs, DBC/C exports and links.

Imports nothing from the rest of piezohil, so amplifier-side tools can use it alone.
See README.md in this directory for the frame layouts.
"""
from .links import Link, LinkClosed, open_link
from .messages import (PROTOCOL_VERSION, Command, CommandCode, Fault, Handshake, InputChannel, InputKind,
                       OutputChannel, Sample, Setpoint, State, Status)

__all__ = ["PROTOCOL_VERSION", "Command", "CommandCode", "Fault", "Handshake", "InputChannel", "InputKind",
           "Link", "LinkClosed", "OutputChannel", "Sample", "Setpoint", "State", "Status", "open_link"]
