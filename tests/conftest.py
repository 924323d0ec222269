"""Shared pytest fixtures (generic; any test module may use them).

- `fmu_paths`: {'me': Path, 'cs': Path} of LWRPitch.LWR4PlusPitch's FMUs
  (FMI 3.0 ME, FMI 2.0 CS). Uses fmus/ when both files are newer than every
  source they are built from (modelica/, model/, export/), otherwise builds
  them once per session into a temporary directory (fmus/ is never written
  by the tests).
- `build_model_fmus`: callable model_name -> {'me': Path, 'cs': Path}; builds
  the FMUs of any model of the package once per session into a temporary
  directory (e.g. 'LWRPitch.TwoLinkElasticElbow').
"""
from __future__ import annotations

from pathlib import Path

import pytest

PROJECT_DIR = Path(__file__).resolve().parent.parent
MAIN_MODEL = "LWRPitch.LWR4PlusPitch"


@pytest.fixture(scope="session")
def build_model_fmus(tmp_path_factory):
    from export.build import build_fmus

    cache: dict[str, dict[str, Path]] = {}

    def build(model_name: str) -> dict[str, Path]:
        if model_name not in cache:
            out = tmp_path_factory.mktemp(model_name.split(".")[-1] + "_fmus")
            cache[model_name] = build_fmus(model_name, out)
        return cache[model_name]

    return build


@pytest.fixture(scope="session")
def fmu_paths(build_model_fmus) -> dict[str, Path]:
    from export.build import fmu_names, up_to_date

    fmus = PROJECT_DIR / "fmus"
    if up_to_date(MAIN_MODEL, fmus):
        return {kind: fmus / name for kind, name in fmu_names(MAIN_MODEL).items()}
    return build_model_fmus(MAIN_MODEL)
