"""Errors of the FMU export (one clear paragraph each, no traceback at the CLI)."""


class ExportError(RuntimeError):
    """The FMU could not be built or is not standard; the message says which file and why."""


class InputError(ExportError):
    """An input of the export that cannot be used (an --out or --modelica-dir path); exit status 2, as a
    Modelica source error, and raised before any build work."""
