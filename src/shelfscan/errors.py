"""One root for every error shelfscan raises on purpose; the CLI turns these into one line + exit 2."""


class ShelfscanError(Exception):
    """Root of all expected errors (bad input, bad configuration)."""


class InputError(ShelfscanError):
    """A file or a field inside it is missing, malformed or inconsistent."""


class ConfigError(ShelfscanError):
    """A parameter or configuration file value is invalid."""


class FrameError(InputError):
    """One message cannot be used (broken image, size disagreeing with camera_info, ...).

    Fatal when it happens before anything was integrated (the recording is wrong), counted and
    skipped afterwards (one frame is wrong). `reason` is the short key under which it is counted.
    """

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class FrameSkipped(ShelfscanError):
    """One frame is left out for one model. Per-frame, never fatal; `reason` is the count key."""

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class LookupFailed(FrameSkipped):
    """A transform cannot be looked up (outside the buffer, gap, disconnected tree)."""
