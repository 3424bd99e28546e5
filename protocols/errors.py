"""Errors raised by the wire contract. Each message says what was wrong and where."""


class HilbridgeError(Exception):
    """Root of every error hilbridge raises on purpose (protocols, firmware_sim, bridge).

    The command line prints these as one line, ``hilbridge: error: …`` (``--debug`` shows the
    traceback); anything else that escapes is a bug. Subclasses also derive from the builtin
    they refine (ValueError for bad input, RuntimeError for a failed run), so callers that
    catch those keep working. ``detail`` holds what does not fit the line (a node process's
    stderr); the command line shows it with ``--debug``.
    """

    detail: str = ""


class ProtocolError(HilbridgeError, ValueError):
    """Base class for wire-contract errors."""


class FrameError(ProtocolError):
    """A frame that cannot be decoded: wrong length, unknown ID, bad field."""


class HarnessError(ProtocolError):
    """A harness (set of wires and buses) that is inconsistent or does not fit its buses."""
