"""The project's error kinds.

Every error a user can fix is a :class:`DsdError`: the CLI prints its message as one line
on stderr and exits with code 2. Messages name the file or field, what was expected, what
was found, and the fix.
"""

from __future__ import annotations


class DsdError(Exception):
    """A problem with the user's input or usage (CLI exit code 2)."""

    exit_code = 2


class ConfigError(DsdError):
    """An option or configuration value is invalid."""


class DatasetError(DsdError):
    """A dataset root, split file, image or calibration file is missing or malformed."""


class CacheError(DsdError):
    """A feature cache is missing, incompatible or corrupt."""


class CheckpointError(DsdError):
    """A weights file does not match the expected architecture or format."""


class StaleFitError(CheckpointError):
    """A model folder holds a finished fit with other options or data (``--restart`` refits it)."""


class ScoresError(DsdError):
    """A scores file is missing columns, holds NaN, or lacks a requested split."""


class BusyError(DsdError):
    """Another live process is writing the same output right now (its pid is in the message)."""


class ChecksFailed(DsdError):
    """A self-check (``dsdtool doctor --run``) found a failure: exit 1, the message names the first."""

    exit_code = 1
