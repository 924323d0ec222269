"""Errors of the FMU export (one clear paragraph each, no traceback at the CLI)."""


class ExportError(RuntimeError):
    """The FMU could not be built or is not standard; the message says which file and why."""
