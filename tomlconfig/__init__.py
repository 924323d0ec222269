"""Reading a TOML config file, with errors that name the file and the field.

Shared by the planner (planner/config.py) and the co-simulation (cosim/config.py), which each check their own
fields and raise their own error class; this module holds what the two did alike:
- `read_toml(path, error)`: the parsed file, or `error` in one sentence for a missing, unreadable, non-UTF-8
  or invalid-TOML file (the TOML parser's line and column included);
- `DefaultConfig(path)`: the documented default config, whose values fill the fields a config leaves out
  (so that every number lives in one place, with its source) and whose fields are the known ones;
- `check_fields(table, known, where, error, ...)`: a table's unknown field refused, with the closest known
  name as a hint (a misspelt field would otherwise take its default in silence);
- `model_mismatch(config, named, model, other)`: the message for a config whose [plant] model is not the one the
  command line names (--model, the Makefile's MODEL), or None.

Inputs: a path, a table (dict), an exception class. Outputs: dicts; nothing is written.
"""
from __future__ import annotations

import copy
import difflib
import tomllib
from functools import cached_property
from pathlib import Path


def read_toml(path: str | Path, error: type[Exception]) -> dict:
    """The TOML file at `path` parsed, or `error` naming the file and what is wrong with it."""
    src = str(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(f"config file {src} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"config file {src} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"config file {src} is not UTF-8 text, as TOML must be ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:          # a folder, no permission, ...
        raise error(f"config file {src} cannot be read: {exc.strerror or exc}") from None


class DefaultConfig:
    """The default config of a tool, read once: `value(section, key)` is the field a config leaves out,
    `fields(section)` the names a section may hold."""

    def __init__(self, path: Path):
        self.path = Path(path)

    @cached_property
    def table(self) -> dict:
        # a broken default is the project's bug, not the user's: tomllib's own error, with the file named
        try:
            return tomllib.loads(self.path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise RuntimeError(f"the default config {self.path} is not valid TOML: {exc}") from exc

    def value(self, section: str, key: str):
        """A copy of the default's value (a copy: a caller may change lists and tables it is given)."""
        return copy.deepcopy(self.table[section][key])

    def fields(self, section: str) -> set[str]:
        return set(self.table[section])


def check_fields(table, known, where: str, error: type[Exception], documented_by: str | None = None,
                 kind: str = "field") -> None:
    """Refuse a `table` that is not a table, or that holds a `kind` (field, or section at the top level) not
    among `known`.

    `where` names the file and section in the message (e.g. "plan.toml [vhc]"); `documented_by` names the
    file that documents each field."""
    if not isinstance(table, dict):
        raise error(f"{where} must be a table of {kind}s, got {table!r}")
    known = sorted(known)
    unknown = sorted(set(table) - set(known))
    if unknown:
        hints = [f"'{k}' (did you mean '{m[0]}'?)" if (m := difflib.get_close_matches(k, known, 1)) else f"'{k}'"
                 for k in unknown]
        doc = f" ({documented_by} documents each)" if documented_by else ""
        raise error(f"{where}: unknown {kind}(s) {', '.join(hints)}; the {kind}s are {', '.join(known)}{doc}")


def model_mismatch(config, named: str, model: str | None, other: str) -> str | None:
    """None if `model` (--model: the Makefile's MODEL, which the FMUs are exported for) is None or the config's
    [plant] model `named`; else the message that says where to set it (`other`: the config of the other stage,
    which names the model too)."""
    if model is None or named == model:
        return None
    return (f"{config}: [plant] model = \"{named}\", but --model (the Makefile's MODEL, which the FMUs are exported "
            f"for) is {model}: set [plant] model = \"{model}\" in {config}, and in {other} too")
