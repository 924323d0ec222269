"""Build both FMUs of a model into a directory, atomically.

Input: a Modelica model name (e.g. 'LWRPitch.LWR4PlusPitch'), the output
directory, optionally another Modelica package directory.
Output: <out>/<Model>_me.fmu (FMI 3.0 ME) and <out>/<Model>_cs.fmu
(FMI 2.0 CS). Everything is built and checked (`verify.check_fmu`) in a
staging directory inside <out>; only finished, standard FMUs are moved into
place with os.replace, so a failure leaves the previous FMUs untouched and
no partial file behind.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from model import MODELICA_DIR, load_plant

from .errors import ExportError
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
    files = [p for p in Path(modelica_dir).rglob("*") if p.suffix == ".mo" or p.name == "package.order"]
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


def build_fmus(model_name: str, out_dir: Path, modelica_dir: Path = MODELICA_DIR,
               kinds: tuple[str, ...] = KINDS) -> dict[str, Path]:
    """Build, check and atomically install the FMUs of `model_name`; returns {kind: path}."""
    out_dir = Path(out_dir).resolve()
    plant = load_plant(model_name, Path(modelica_dir))  # ModelicaError propagates to the caller
    out_dir.mkdir(parents=True, exist_ok=True)
    names = fmu_names(model_name)
    stage = Path(tempfile.mkdtemp(prefix=".build-", dir=out_dir))
    try:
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
        return result
    finally:
        shutil.rmtree(stage, ignore_errors=True)
