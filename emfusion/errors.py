"""Exception hierarchy: the CLI turns any EmfusionError into a one-line message.

Bad arguments to a library call raise :class:`ArgumentError` (a ValueError); known
run-time failures of an estimator on its input raise :class:`EstimationError`.
"""


class EmfusionError(Exception):
    """Base class of every error emfusion raises on purpose."""


class ConfigError(EmfusionError):
    """A configuration file is missing, malformed or has an invalid value (names file and key)."""


class DiveError(EmfusionError):
    """A dive file cannot be read or a message in it is invalid (names file, topic and stamp)."""


class EstimationError(EmfusionError):
    """An estimator cannot run on the given input (e.g. no handshake possible, a failed
    optimisation, too short a record)."""


class ArgumentError(EmfusionError, ValueError):
    """A bad argument to a library call (a parameter out of range, mismatched array
    lengths, a wrong frame): a ValueError that names the argument."""


class OutputError(EmfusionError):
    """An output path cannot be written (names the option and the path)."""
