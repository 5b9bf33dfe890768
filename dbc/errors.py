"""The wire protocol's exceptions: one root, purpose-named children (received frames never raise)."""

from __future__ import annotations


class ProtocolError(Exception):
    """Root of every error raised by the ``dbc`` package."""


class DbcError(ProtocolError):
    """The DBC file cannot be read or breaks a rule the codec relies on (the message names file and item)."""


class UnknownMessageError(ProtocolError, LookupError):
    """A message asked for by base name and finger is not in the DBC."""


class EncodeError(ProtocolError, ValueError):
    """Values cannot be encoded into a frame: a missing or unknown signal, NaN, a bad enum value."""
