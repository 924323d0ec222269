"""On-disk cache of `load_plant`'s result, keyed by everything the plant is derived from.

Why: translating the Modelica package costs about 0.8 s per process. That is the pymoca parse and flatten,
the CasADi generation, and the symbolic solution of the implicit equations. Every `python -m planner`,
`python -m cosim` and `python -m export` would pay it again for the same source.

An entry holds the plant's expressions (xdot, y, the residual r) as one serialised CasADi Function of
(x, u, p, qdd), called again on fresh symbols when the entry is read. That replays the same operations:
the ODE's generated C code is identical to a fresh translation's (tested). The names, units, defaults and
the experiment are stored as JSON. The Modelica source stays the one source of truth; the cache is
derived from it like the FMUs are.

Key: sha256 of the model name, every `.mo` file of the package (relative path and bytes) and its package.order
files, the source of this package (`model/*.py`, the translation code) and the casadi and pymoca versions. A
changed source is a different key: it is translated anew, and a Modelica error is raised as before (nothing is
cached then).

Location: `build/plant-cache/` of the project, or the directory in `$PLANT_CACHE` (`off` disables the
cache). Entries are written atomically (temporary file, then rename). An entry that cannot be read (a
truncated file, another format) is translated anew and overwritten. A cache that cannot be written is
skipped: it only saves time.

Pruning: every edit of a `.mo` file or of the translation code makes a new key, so the entries of a model
would pile up. After writing an entry, only the `KEEP` most recently used entries of that model are kept
(a hit marks its entry as used), and temporary files older than an hour (of a killed process) are removed.
Another checkout sharing the cache through `$PLANT_CACHE` keeps its entry as long as it uses it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from .modelica_import import library_dirs, package_orders, source_files
from .plant import Plant, Variable

FORMAT = 2     # 2: variables carry their declared min/max
KEEP = 8       # entries per model (about 60 kB each)
STALE_TMP_S = 3600.0
DEFAULT_DIR = Path(__file__).resolve().parent.parent / "build" / "plant-cache"
_TRANSLATION_CODE = sorted(Path(__file__).resolve().parent.glob("*.py"))


def cache_dir() -> Path | None:
    """The cache directory, or None when `$PLANT_CACHE` is `off`."""
    env = os.environ.get("PLANT_CACHE", "").strip()
    if env.lower() == "off":
        return None
    return Path(env) if env else DEFAULT_DIR


def cache_key(model_name: str, modelica_dir: Path) -> str:
    h = hashlib.sha256()
    h.update(f"format {FORMAT}\nmodel {model_name}\n".encode())
    h.update(f"casadi {ca.__version__}\npymoca {metadata.version('pymoca')}\n".encode())
    for path in source_files(modelica_dir):      # the user's folder and the shipped library it may use
        folder = next(d for d in library_dirs(modelica_dir) if path.is_relative_to(d))
        h.update(f"mo {path.relative_to(folder).as_posix()}\n".encode())
        h.update(path.read_bytes())
    for path in package_orders(modelica_dir):     # checked by the translation: an edited one is translated anew
        folder = next(d for d in library_dirs(modelica_dir) if path.is_relative_to(d))
        h.update(f"order {path.relative_to(folder).as_posix()}\n".encode())
        h.update(path.read_bytes())
    for path in _TRANSLATION_CODE:
        h.update(f"py {path.name}\n".encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def cached_plant(model_name: str, modelica_dir: Path, translate: Callable[[str, Path], Plant]) -> Plant:
    """The plant of `model_name` from the cache, or `translate(model_name, modelica_dir)` stored there."""
    modelica_dir = Path(modelica_dir)
    root = cache_dir()
    if root is None:
        return translate(model_name, modelica_dir)
    key = cache_key(model_name, modelica_dir)
    entry = root / f"{model_name}-{key[:20]}.json"
    plant = _read(entry, key, modelica_dir)
    if plant is None:
        plant = translate(model_name, modelica_dir)
        if _write(entry, key, plant):
            _prune(root, model_name, keep=entry)
    else:
        _mark_used(entry)
    return plant


def _mark_used(entry: Path) -> None:
    try:
        os.utime(entry)
    except OSError:
        pass    # a read-only cache: pruning then keeps the newest written instead of the newest used


def _prune(root: Path, model_name: str, keep: Path) -> None:
    """Remove all but the KEEP most recently used entries of `model_name` (never `keep`, the one just written)
    and stale temporary files. Races with another process are harmless: a removed entry is a miss."""
    now = time.time()

    def age(path: Path) -> float:
        try:
            return now - path.stat().st_mtime
        except OSError:
            return math.inf

    entries = sorted((p for p in root.glob(f"{model_name}-*.json") if p != keep), key=age)
    stale = entries[KEEP - 1:] + [p for p in root.glob(".*.tmp") if age(p) > STALE_TMP_S]
    for path in stale:
        try:
            path.unlink()
        except OSError:
            pass


def _variables(vs: list[Variable]) -> list[dict]:
    # an unbounded min/max is stored as null: JSON has no infinity
    return [dict(name=v.name, kind=v.kind, unit=v.unit, description=v.description, value=v.value, start=v.start,
                 min=v.min if np.isfinite(v.min) else None, max=v.max if np.isfinite(v.max) else None) for v in vs]


def _variable(d: dict) -> Variable:
    lo, hi = d.pop("min"), d.pop("max")
    return Variable(**d, min=-np.inf if lo is None else lo, max=np.inf if hi is None else hi)


def _write(entry: Path, key: str, plant: Plant) -> bool:
    exprs = ca.Function("plant_expressions", [plant.x, plant.u, plant.p, plant.qdd],
                        [plant.xdot, plant.y, plant.residual_expr])
    doc = {
        "format": FORMAT, "key": key, "name": plant.name,
        "states": _variables(plant.states), "inputs": _variables(plant.inputs),
        "outputs": _variables(plant.outputs), "parameters": _variables(plant.parameters),
        "experiment": plant.experiment, "positions": plant.positions, "velocities": plant.velocities,
        "expressions": exprs.serialize(),
    }
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=entry.parent, prefix=f".{entry.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(doc, fh)
            os.chmod(tmp, 0o644)     # mkstemp's 0600 would hide the entry from other users of the checkout
            os.replace(tmp, entry)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError:
        return False    # read-only checkout or full disk: the plant was translated, only the time is lost
    return True


def _read(entry: Path, key: str, modelica_dir: Path) -> Plant | None:
    try:
        doc = json.loads(entry.read_text(encoding="utf-8"))
        if doc.get("format") != FORMAT or doc.get("key") != key:
            return None
        exprs = ca.Function.deserialize(doc["expressions"])
        # the same symbol names as load_plant's, so that printed expressions read the same
        x, u, p, qdd = (ca.SX.sym(n, exprs.size1_in(i)) for i, n in enumerate(("x", "u", "p", "qdd")))
        xdot, y, r = exprs(x, u, p, qdd)
        variables = {k: [_variable(d) for d in doc[k]] for k in ("states", "inputs", "outputs", "parameters")}
        return Plant(name=doc["name"], source_files=source_files(modelica_dir), experiment=doc["experiment"],
                     x=x, u=u, p=p, xdot=xdot, y=y, positions=doc["positions"], velocities=doc["velocities"],
                     residual_expr=r, qdd=qdd, **variables)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        return None     # missing, truncated or of another layout: translate anew
