"""The one exception root of softsmith and its subclasses.

Each subclass also inherits the builtin it refines, so callers that know only the builtin
(``except ValueError``) still catch it, and callers that want every softsmith failure catch
:class:`SoftsmithError`.
"""

from __future__ import annotations


class SoftsmithError(Exception):
    """Root of every error raised by softsmith on purpose."""


class ConfigError(SoftsmithError, ValueError):
    """A configuration file, override or parameter is invalid (names the key and the reason)."""


class MessageError(SoftsmithError, ValueError):
    """A bus message does not decode: wrong schema version, type, shape, or a non-finite value."""


class InputError(SoftsmithError, ValueError):
    """An algorithm object got an input of the wrong shape or a non-finite value; its state is unchanged."""


class NumericalError(SoftsmithError, ArithmeticError):
    """An algorithm's state became numerically unhealthy (non-finite, lost positive definiteness)."""


class DeviceError(SoftsmithError, OSError):
    """A device (serial port, servo bus, tracker) failed or answered out of protocol."""


class RecordingError(SoftsmithError, ValueError):
    """A recording or trace file is unreadable, truncated, or lacks what is needed."""


class BusError(SoftsmithError, RuntimeError):
    """The middleware could not be opened or used."""
