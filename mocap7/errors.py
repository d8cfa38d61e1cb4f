"""Domain errors. Every error a user can cause is one of these; the CLI turns
them into one line on stderr and the exit code below. Never raise bare
Exception or use assert for bad input."""

# Documented exit codes (docs/cli.md).
EXIT_OK = 0
EXIT_FAILED = 1      # generic failure (e.g. some takes of a batch failed)
EXIT_USAGE = 2       # bad options / values (click's own code for usage errors)
EXIT_DEVICE = 3      # the serial port or the flock
EXIT_DATA = 4        # an input file is missing, unreadable, malformed
EXIT_OUTPUT = 5      # an output cannot be written
EXIT_GATE = 6        # evaluate --max / check: a bound was broken
EXIT_INTERRUPTED = 130


class Mocap7Error(Exception):
    """Base class: a clear one-line message for the user."""
    exit_code = EXIT_FAILED


class UsageError(Mocap7Error):
    exit_code = EXIT_USAGE


class DeviceError(Mocap7Error):
    """The port cannot be opened, the flock does not answer, a bird is missing."""
    exit_code = EXIT_DEVICE


class DataError(Mocap7Error):
    """An input file is not what it should be (not a log, truncated, bad BVH...)."""
    exit_code = EXIT_DATA


class CharacterError(DataError):
    """A character lacks a role the solve needs, or is not a humanoid."""


class CalibrationError(DataError):
    """No calibration pose can be found in the take."""


class OutputError(Mocap7Error):
    """An output file cannot be written (exists, unwritable, disk full)."""
    exit_code = EXIT_OUTPUT


class GateError(Mocap7Error):
    """A regression bound was broken (evaluate --max, check)."""
    exit_code = EXIT_GATE
