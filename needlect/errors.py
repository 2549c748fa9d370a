"""Domain exceptions.

Every message names the file, manifest entry or field at fault and what is wrong with it.
The CLI maps the two families onto exit codes:

* :class:`InvalidInputError` -> exit code 2 (the input cannot be used as given);
* :class:`MeasurementError` -> exit code 3 (the input is valid but the measurement failed,
  e.g. no needle in a scan or a sweep that cannot be fitted).
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INVALID_INPUT = 2
EXIT_MEASUREMENT_FAILED = 3
#: ``needlect calibrate --check``: the recorded result does not reproduce.
EXIT_NOT_REPRODUCED = 4
#: ``calibrate``/``verify --spawn``: the viewer could not be opened (no display, or it did not
#: start); the results and the recording are written.  (5 and 6 are ``needlect snapshot``'s.)
EXIT_NO_VIEWER = 7
#: Interrupted (Ctrl-C): 128 + SIGINT, as a shell reports it.
EXIT_INTERRUPTED = 130
#: The output's reader went away (a closed pipe): 128 + SIGPIPE, as a shell reports a command
#: that a closed pipe ended.
EXIT_CLOSED_PIPE = 141


class NeedlectError(Exception):
    """Base class of every error needlect raises on purpose."""

    exit_code: int = 1


class InvalidInputError(NeedlectError):
    """The input (a file, a folder, a manifest field, an option) is unusable as given."""

    exit_code = EXIT_INVALID_INPUT


class DicomError(InvalidInputError):
    """A DICOM file or series cannot be read or cannot be trusted."""


class ManifestError(InvalidInputError):
    """``study.toml`` is malformed or one of its fields is invalid."""


class WorkerError(NeedlectError):
    """A worker process died while it held part of the study (killed, e.g. by the out-of-memory
    killer); exit code 1."""


class MeasurementError(NeedlectError):
    """The input is valid but the measurement could not be made."""

    exit_code = EXIT_MEASUREMENT_FAILED


class NeedleNotFoundError(MeasurementError):
    """No needle (or no unambiguous needle) was found in a scan."""


class FitError(MeasurementError):
    """The sweep cannot be fitted (too few scans, all y_W equal, |slope| >= 1)."""
