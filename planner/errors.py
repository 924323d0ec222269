"""The planner's one error type: a clear message, the binding constraints, a non-zero exit (CLI)."""
from __future__ import annotations


class PlanError(Exception):
    """Planning failed or the input is invalid.

    `binding` lists the constraints that stop the plan (e.g. 'tau3 max at theta=0.41'),
    so that the message names them; the CLI prints `str(err)` and exits with status 2.
    """

    def __init__(self, message: str, binding: list[str] | None = None):
        self.binding = list(dict.fromkeys(binding or []))   # each constraint once, in the order first named
        self.reason = message        # the message without its binding list: for an error that wraps this one
        if self.binding:
            sep = "" if message.endswith((".", ":")) else "."   # the message's own sentence ends before the list
            message = f"{message}{sep} Binding constraints: {', '.join(self.binding)}."
        super().__init__(message)
