"""Build both FMUs of a model into a directory, atomically.

Input: a Modelica model name (e.g. 'LWRPitch.LWR4PlusPitch'), the output
directory, optionally another Modelica package directory.
Output: <out>/<Model>_me.fmu (FMI 3.0 ME) and <out>/<Model>_cs.fmu
(FMI 2.0 CS and ME). Everything is built and checked (`verify.check_fmu`) in a
staging directory inside <out>; only finished, standard FMUs are moved into
place with os.replace, so a failure leaves the previous FMUs untouched and
no partial file behind (nor the output directory, if the build created it).

Checked before the build: the Modelica directory exists and the output
directory can be created and written (`InputError`); after the translation
(which checks the parameters' defaults against their declared ranges first,
model/plant.py), every variable has a unit the FMUs can declare
(`units.unit_problems`).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from model import MODELICA_DIR, ModelicaError, load_plant
from model.modelica_import import library_dirs
from model.modelica_import import model_file
from model.units import unit_problems

from .errors import ExportError, InputError
from .fmi2_cs import build_cs_fmu
from .fmi3_me import build_me_fmu, model_identifier
from .verify import check_fmu

PROJECT_DIR = Path(__file__).resolve().parent.parent
KINDS = ("me", "cs")


def fmu_names(model_name: str) -> dict[str, str]:
    """{'me': 'LWR4PlusPitch_me.fmu', 'cs': 'LWR4PlusPitch_cs.fmu'}."""
    short = model_name.split(".")[-1]
    return {kind: f"{short}_{kind}.fmu" for kind in KINDS}


def export_sources(modelica_dir: Path = MODELICA_DIR) -> list[Path]:
    """Files the FMUs are built from (the same set as the Makefile's fmu rule)."""
    files = [p for d in library_dirs(modelica_dir) for p in Path(d).rglob("*")
             if p.suffix == ".mo" or p.name == "package.order"]
    files += sorted((PROJECT_DIR / "model").glob("*.py"))
    files += [p for p in (PROJECT_DIR / "export").rglob("*") if p.suffix in (".py", ".c", ".h")]
    return files


def up_to_date(model_name: str, out_dir: Path, modelica_dir: Path = MODELICA_DIR) -> bool:
    """True if both FMUs exist in `out_dir` and are newer than every source file."""
    targets = [Path(out_dir) / n for n in fmu_names(model_name).values()]
    if not all(t.is_file() for t in targets):
        return False
    newest = max(p.stat().st_mtime for p in export_sources(modelica_dir))
    return min(t.stat().st_mtime for t in targets) > newest


def _make_out_dir(out_dir: Path) -> list[Path]:
    """Create `out_dir` and its missing parents; the directories created, deepest first. InputError (with the
    system's reason) if it is a file, lies under a file, or cannot be created: before any build work."""
    created = []
    d = out_dir
    while not d.exists():
        created.append(d)
        d = d.parent
    if not d.is_dir():
        where = "is a file" if d == out_dir else f"is under {d}, which is a file"
        raise InputError(f"--out {out_dir} {where}: it must be a directory for the .fmu files")
    for d in reversed(created):
        try:
            d.mkdir()
        except OSError as exc:
            _remove_empty(created)
            raise InputError(f"--out {out_dir}: cannot create {d}: {exc.strerror}") from None
    return created


def _remove_empty(dirs: list[Path]) -> None:
    for d in dirs:  # deepest first; a directory something else wrote into stays
        try:
            d.rmdir()
        except OSError:
            pass


def build_fmus(model_name: str, out_dir: Path, modelica_dir: Path = MODELICA_DIR,
               kinds: tuple[str, ...] = KINDS) -> dict[str, Path]:
    """Build, check and atomically install the FMUs of `model_name`; returns {kind: path}."""
    out_dir = Path(out_dir).resolve()
    modelica_dir = Path(modelica_dir)
    if not modelica_dir.is_dir():
        what = "is not a directory" if modelica_dir.exists() else "directory does not exist"
        raise InputError(f"--modelica-dir {modelica_dir}: {what} (the directory holding the Modelica package)")
    created = _make_out_dir(out_dir)
    try:
        stage = Path(tempfile.mkdtemp(prefix=".build-", dir=out_dir))
    except OSError as exc:
        _remove_empty(created)
        raise InputError(f"--out {out_dir}: cannot write there: {exc.strerror}") from None
    ok = False
    try:
        plant = load_plant(model_name, modelica_dir)  # ModelicaError propagates to the caller
        problems = unit_problems(plant.states + plant.inputs + plant.outputs + plant.parameters)
        if problems:
            raise ModelicaError(f"{model_file(model_name, modelica_dir)}: {'; '.join(problems)}")
        names = fmu_names(model_name)
        built = {}
        for kind in kinds:
            target = stage / names[kind]
            if model_identifier(plant, kind) != target.stem:
                raise ExportError(f"{target}: FMU file name and model identifier disagree")
            builder = build_me_fmu if kind == "me" else build_cs_fmu
            builder(plant, stage / f"work_{kind}", target)
            problems = check_fmu(target)
            if problems:
                raise ExportError(f"{names[kind]} is not a standard FMU:\n  - " + "\n  - ".join(problems))
            built[kind] = target
        result = {}
        for kind, path in built.items():
            final = out_dir / path.name
            os.replace(path, final)
            result[kind] = final
        ok = True
        return result
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if not ok:
            _remove_empty(created)  # a failed build leaves no output directory it made
