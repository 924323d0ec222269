"""The FMUs are standard: fmpy's validator, an independent XSD/naming check, the model description's content.

Uses the `fmu_paths` fixture (tests/conftest.py): fmus/ if up to date, else
a session build into a temporary directory.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu
from lxml import etree

from export.fmi2_cs import DEFAULT_STEP, STEP_PARAMETER
from export.verify import STRUCTURED_NAME, check_fmu
from model import load_plant

PLANT = "LWRPitch.LWR4PlusPitch"
KINDS = ["me", "cs"]


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


def model_description(path) -> etree._Element:
    with zipfile.ZipFile(path) as zf:
        return etree.fromstring(zf.read("modelDescription.xml"))


@pytest.mark.parametrize("kind", KINDS)
def test_fmpy_validation_reports_no_problem(fmu_paths, kind):
    assert validate_fmu(str(fmu_paths[kind])) == []


@pytest.mark.parametrize("kind", KINDS)
def test_independent_check_reports_no_problem(fmu_paths, kind):
    """XSD schema, naming convention, units, states, parameters, exported binary symbols."""
    assert check_fmu(fmu_paths[kind]) == []


@pytest.mark.parametrize("kind", KINDS)
def test_the_archive_unpacks_readable_and_not_world_writable(fmu_paths, kind, tmp_path):
    """An importer that keeps the archive's modes (unzip, shutil.unpack_archive) had unpacked the ME FMU's files
    0666, its shared library included, and the CS FMU's modelDescription.xml 0600 (export/archive.py); the check
    names such an entry."""
    import os
    import shutil
    import stat

    from export.archive import permission_problems

    # the file itself as an export writes any file (umask), not mkstemp's 0600 of the rewrite
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(fmu_paths[kind].stat().st_mode) == 0o666 & ~umask
    with zipfile.ZipFile(fmu_paths[kind]) as zf:
        modes = {i.filename: stat.S_IMODE(i.external_attr >> 16) for i in zf.infolist()}
        assert permission_problems(zf) == []
    assert all(m == (0o755 if name.startswith("binaries/") or name.endswith("/") else 0o644)
               for name, m in modes.items()), modes
    shutil.unpack_archive(fmu_paths[kind], tmp_path / "x", "zip")
    xml = tmp_path / "x" / "modelDescription.xml"
    assert stat.S_IMODE(xml.stat().st_mode) & 0o444 == 0o444
    # an archive as CasADi packed it: world-writable entries, named
    bad = tmp_path / "bad.fmu"
    with zipfile.ZipFile(fmu_paths[kind]) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            info.external_attr = (0o100666 << 16)
            dst.writestr(info, src.read(info.filename))
    with zipfile.ZipFile(bad) as zf:
        assert any("modelDescription.xml unpacks world-writable (mode 666)" in p for p in permission_problems(zf))


def test_a_rebuild_of_the_same_model_has_the_same_identity(fmu_paths, plant, tmp_path):
    """The ME FMU's instantiationToken, like the CS FMU's guid, comes from its sources: a rebuild of the same model
    has the same one (CasADi's was random per build, so a tool that caches FMUs by token re-imported each)."""
    from export.fmi3_me import build_me_fmu

    again = build_me_fmu(plant, tmp_path / "work", tmp_path / fmu_paths["me"].name)
    tokens = [model_description(p).get("instantiationToken") for p in (fmu_paths["me"], again)]
    assert tokens[0] == tokens[1] and tokens[0].startswith("{"), tokens
    with zipfile.ZipFile(again) as zf:      # the token the binary checks is the XML's
        wrap = next(n for n in zf.namelist() if n.endswith("_wrap.c"))
        assert f'FMU_INSTANTIATION_TOKEN "{tokens[1]}"' in zf.read(wrap).decode()


def test_structured_name_grammar():
    good = ["q[1]", "wrist.delta", "der(q[1])", "der(wrist.ddelta)", "a.b[2,3].c", "rk4.h", "der(x,2)"]
    bad = ["__assign__der(q[1])__", "q[]", "1x", "der(q[1]", "wrist..delta", "q[1].", "a b"]
    assert all(STRUCTURED_NAME.match(n) for n in good)
    assert not any(STRUCTURED_NAME.match(n) for n in bad)


def test_me_model_description_is_repaired(fmu_paths, plant):
    root = model_description(fmu_paths["me"])
    assert root.get("fmiVersion") == "3.0"
    variables = {el.get("name"): el for el in root.find("ModelVariables")}
    assert not [n for n in variables if n.startswith("__")], "CasADi-internal variables left in the FMU"
    state_vrs = set()
    for v in plant.states:
        el = variables[v.name]
        assert el.get("initial") == "exact" and float(el.get("start")) == v.start
        assert el.get("unit") == v.unit
        state_vrs.add(el.get("valueReference"))
        assert variables[f"der({v.name})"].get("unit"), f"der({v.name}) has no unit"
    initial_unknowns = {el.get("valueReference") for el in root.iterfind("ModelStructure/InitialUnknown")}
    assert not initial_unknowns & state_vrs, "exact states must not be InitialUnknowns"
    expected = {variables[v.name].get("valueReference") for v in plant.outputs}
    expected |= {variables[f"der({v.name})"].get("valueReference") for v in plant.states}
    assert initial_unknowns == expected
    units = {u.get("name") for u in root.iterfind("UnitDefinitions/Unit")}
    assert set(plant.units) <= units


@pytest.mark.parametrize("kind", KINDS)
def test_parameters_inputs_outputs_by_name(fmu_paths, plant, kind):
    """Every plant parameter is a tunable parameter with its Modelica default; inputs/outputs have units and descriptions."""
    root = model_description(fmu_paths[kind])
    version = root.get("fmiVersion")
    variables = {el.get("name"): el for el in root.find("ModelVariables")}

    def attr(el, key):
        if version == "2.0" and el.get(key) is None:
            return el[0].get(key)
        return el.get(key)

    for v in plant.parameters:
        el = variables[v.name]
        assert el.get("causality") == "parameter" and el.get("variability") == "tunable"
        assert float(attr(el, "start")) == v.value
        assert attr(el, "unit") == v.unit
        assert el.get("description") == v.description
    for v in plant.inputs:
        assert variables[v.name].get("causality") == "input" and attr(variables[v.name], "unit") == v.unit
    for v in plant.outputs:
        el = variables[v.name]
        assert el.get("causality") == "output" and attr(el, "unit") == v.unit and el.get("description")
    exp = root.find("DefaultExperiment")
    assert float(exp.get("stopTime")) == plant.experiment["StopTime"]
    assert float(exp.get("stepSize")) == plant.experiment["Interval"]


def test_cs_internal_step_parameter(fmu_paths):
    root = model_description(fmu_paths["cs"])
    el = next(e for e in root.find("ModelVariables") if e.get("name") == STEP_PARAMETER)
    assert el.get("causality") == "parameter" and el.get("variability") == "tunable"
    assert float(el[0].get("start")) == DEFAULT_STEP <= 2.5e-4


def test_cs_model_structure_indices(fmu_paths, plant):
    """FMI 2.0 ModelStructure refers to 1-based ModelVariables indices; InitialUnknowns are sorted."""
    root = model_description(fmu_paths["cs"])
    names = [el.get("name") for el in root.find("ModelVariables")]
    outputs = [names[int(u.get("index")) - 1] for u in root.iterfind("ModelStructure/Outputs/Unknown")]
    assert outputs == plant.output_names
    ders = [names[int(u.get("index")) - 1] for u in root.iterfind("ModelStructure/Derivatives/Unknown")]
    assert ders == [f"der({n})" for n in plant.state_names]
    init = [int(u.get("index")) for u in root.iterfind("ModelStructure/InitialUnknowns/Unknown")]
    assert init == sorted(init)
    # the tool point x depends on the joint angles, not on motor states or inputs
    x_deps = next(u for u in root.iterfind("ModelStructure/Outputs/Unknown") if names[int(u.get("index")) - 1] == "x")
    assert sorted(names[int(i) - 1] for i in x_deps.get("dependencies").split()) == ["q[1]", "q[2]", "q[3]"]


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_every_derivative_and_output_declares_the_states_and_inputs_it_depends_on(fmu_paths, plant, kind):
    """<ModelStructure> of both FMUs against the plant's own Jacobian sparsity (states and inputs): the inputs had
    been droppable from the derivatives' dependencies unnoticed (a mutation review; only x's were tested)."""
    import casadi as ca

    root = model_description(fmu_paths[kind])
    elements = list(root.find("ModelVariables"))
    if kind == "cs":        # FMI 2.0: 1-based indices into ModelVariables
        name_of = {str(i + 1): el.get("name") for i, el in enumerate(elements)}
        unknowns = {"Derivatives": root.iterfind("ModelStructure/Derivatives/Unknown"),
                    "Outputs": root.iterfind("ModelStructure/Outputs/Unknown")}
        key = "index"
    else:                   # FMI 3.0: value references
        name_of = {el.get("valueReference"): el.get("name") for el in elements}
        unknowns = {"Derivatives": root.iterfind("ModelStructure/ContinuousStateDerivative"),
                    "Outputs": root.iterfind("ModelStructure/Output")}
        key = "valueReference"
    expected = {}
    for rows, names in ((plant.xdot, [f"der({n})" for n in plant.state_names]), (plant.y, plant.output_names)):
        for wrt, wrt_names in ((plant.x, plant.state_names), (plant.u, plant.input_names)):
            r, c = ca.jacobian(rows, wrt).sparsity().get_triplet()
            for i, j in zip(r, c):
                expected.setdefault(names[i], set()).add(wrt_names[j])
    seen = 0
    for part, elements_of in unknowns.items():
        for u in elements_of:
            name = name_of[u.get(key)]
            declared = {name_of[d] for d in (u.get("dependencies") or "").split()}
            assert declared == expected.get(name, set()), (part, name, declared, expected.get(name))
            seen += 1
    assert seen == len(plant.state_names) + len(plant.output_names)


@pytest.mark.parametrize("kind", KINDS)
def test_simulates_with_validation(fmu_paths, plant, kind):
    res = simulate_fmu(str(fmu_paths[kind]), validate=True, stop_time=0.2, output_interval=1e-3,
                       start_values={"q[1]": 0.5, "tau1": 10.0})
    assert list(res.dtype.names) == ["time"] + plant.output_names
    assert len(res) == 201
    assert all(np.all(np.isfinite(res[n])) for n in plant.output_names)
    assert res["q1"][0] == 0.5 and res["q1"][-1] != 0.5


@pytest.mark.parametrize("kind", KINDS)
def test_its_sources_are_iso_c(fmu_paths, kind, tmp_path):
    """Another platform builds the FMU from its sources/ (the only route to Windows): MSVC refuses what ISO C does
    not have, and CasADi's wrapper had zero-size arrays and empty initialisers (export/fmi3_me.py _iso_c_arrays).
    Every source file compiles with gcc -std=c99 -pedantic-errors."""
    import shutil
    import subprocess

    import fmpy

    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    with zipfile.ZipFile(fmu_paths[kind]) as zf:
        zf.extractall(tmp_path)
    sources = sorted((tmp_path / "sources").glob("*.c"))
    assert sources
    for c in sources:
        r = subprocess.run(["gcc", "-std=c99", "-pedantic-errors", "-c", f"-I{Path(fmpy.__file__).parent / 'c-code'}",
                            f"-I{tmp_path / 'sources'}", str(c), "-o", str(tmp_path / (c.stem + ".o"))],
                           capture_output=True, text=True)
        assert r.returncode == 0, f"{c.name}:\n{r.stderr[:2000]}"


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_from_its_sources_simulates_the_same(fmu_paths, plant, kind, tmp_path, monkeypatch):
    """Another platform's importer compiles the FMU from its sources/ (FMPy's CMake build, from the
    <SourceFiles> or buildDescription.xml the FMU declares): without its shipped binary, rebuilt that way,
    it gives the shipped binary's results."""
    import os
    import shutil
    import sys

    from fmpy.build import build_platform_binary

    unzipped = tmp_path / kind
    with zipfile.ZipFile(fmu_paths[kind]) as zf:
        zf.extractall(unzipped)
    shutil.rmtree(unzipped / "binaries")
    # fmpy's cmake dependency sits next to this interpreter (the venv), which make test does not put on PATH
    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped.resolve(), build_dir=tmp_path / "build")
    assert list((unzipped / "binaries").rglob("*.so")), "no binary built"
    run = dict(stop_time=0.2, output_interval=1e-3, start_values={"q[1]": 0.5, "tau1": 10.0, "tau3": 0.5})
    shipped = simulate_fmu(str(fmu_paths[kind]), **run)
    rebuilt = simulate_fmu(str(unzipped), **run)
    for n in plant.output_names:
        np.testing.assert_allclose(rebuilt[n], shipped[n], rtol=1e-9, atol=1e-12, err_msg=n)


def test_the_source_files_its_build_description_lists_build_the_fmu(fmu_paths, tmp_path):
    """FMI 3.0 section 2.5.1: buildDescription.xml lists the source files an importer compiles. CasADi listed its
    header among them, and a build that compiles each listed file and links them failed ("LWR4PlusPitch_me.h.o:
    file not recognized"). Built so, with fmpy's headers, the binary exports the FMI functions."""
    import ctypes
    import subprocess

    import fmpy

    with zipfile.ZipFile(fmu_paths["me"]) as zf:
        zf.extractall(tmp_path)
    sources = tmp_path / "sources"
    listed = [el.get("name") for el in etree.parse(str(sources / "buildDescription.xml")).iter("SourceFile")]
    assert listed and all(name.endswith(".c") for name in listed), listed
    headers = Path(fmpy.__file__).parent / "c-code"
    objects = []
    for name in listed:
        obj = tmp_path / f"{name}.o"
        subprocess.run(["gcc", "-c", "-fPIC", "-O0", f"-I{sources}", f"-I{headers}", str(sources / name), "-o", str(obj)],
                       check=True, capture_output=True)
        objects.append(str(obj))
    so = tmp_path / "rebuilt.so"
    subprocess.run(["gcc", "-shared", *objects, "-o", str(so), "-lm"], check=True, capture_output=True)
    assert hasattr(ctypes.CDLL(str(so)), "fmi3InstantiateModelExchange")


def test_two_fmus_built_from_their_sources_link_into_one_program(fmu_paths, build_model_fmus, tmp_path):
    """Static linking, what FMI3_FUNCTION_PREFIX is for: the FMI 3.0 FMUs of two models, each compiled from its
    sources/ with its own prefix, link into one shared object. CasADi's wrapper defined evaluate, start, x_vr,
    var_offset, ... with external linkage in both ("multiple definition of `evaluate'")."""
    import fmpy

    lib, prefixes = _linked_with_prefixes((fmu_paths["me"], build_model_fmus("LWRPitch.TwoLinkElasticElbow")["me"]),
                                          tmp_path, Path(fmpy.__file__).parent / "c-code", "FMI3_FUNCTION_PREFIX")
    assert all(hasattr(lib, f"{p}fmi3InstantiateModelExchange") for p in prefixes)


def _linked_with_prefixes(fmus, tmp_path: Path, headers: Path, prefix_macro: str):
    """Each FMU compiled from its sources/ (those its buildDescription.xml lists, or every .c) with `prefix_macro`
    its own prefix, <file stem>_, and all linked into one shared object: (the loaded object, the prefixes)."""
    import ctypes
    import subprocess

    objects, prefixes = [], []
    for path in fmus:
        unzipped = tmp_path / path.stem
        with zipfile.ZipFile(path) as zf:
            zf.extractall(unzipped)
        sources = unzipped / "sources"
        description = sources / "buildDescription.xml"
        names = ([el.get("name") for el in etree.parse(str(description)).iter("SourceFile")] if description.is_file()
                 else sorted(p.name for p in sources.glob("*.c")))
        prefix = f"{path.stem}_"
        prefixes.append(prefix)
        for name in names:
            obj = tmp_path / f"{path.stem}-{name}.o"
            subprocess.run(["gcc", "-c", "-fPIC", "-O0", f"-D{prefix_macro}={prefix}", f"-I{sources}", f"-I{headers}",
                            str(sources / name), "-o", str(obj)], check=True, capture_output=True)
            objects.append(str(obj))
    so = tmp_path / "both.so"
    link = subprocess.run(["gcc", "-shared", *objects, "-o", str(so), "-lm"], capture_output=True, text=True)
    assert link.returncode == 0, link.stderr[-2000:]
    return ctypes.CDLL(str(so)), prefixes


def test_two_fmi2_fmus_built_from_their_sources_link_into_one_program(fmu_paths, build_model_fmus, tmp_path):
    """The same for the FMI 2.0 FMUs, each compiled with its own FMI2_FUNCTION_PREFIX. fmpy's copy of
    fmi2Functions.h ignores the prefix (its fmi2FullName adds none); the standard's definition is put back in a
    copy here. The CasADi functions were fmu_step, fmu_eval and their helpers in every model ("multiple
    definition of `fmu_step'"); they are the model's, <id>_step, ..."""
    import shutil

    import fmpy

    headers = tmp_path / "headers"
    shutil.copytree(Path(fmpy.__file__).parent / "c-code", headers)
    fmi2 = headers / "fmi2Functions.h"
    ignoring = "#define fmi2FullName(name) name"
    assert ignoring in fmi2.read_text()
    fmi2.write_text(fmi2.read_text().replace(ignoring, """#ifdef FMI2_FUNCTION_PREFIX
#define fmi2Paste(a, b) a ## b
#define fmi2PasteB(a, b) fmi2Paste(a, b)
#define fmi2FullName(name) fmi2PasteB(FMI2_FUNCTION_PREFIX, name)
#else
#define fmi2FullName(name) name
#endif"""))
    lib, prefixes = _linked_with_prefixes((fmu_paths["cs"], build_model_fmus("LWRPitch.TwoLinkElasticElbow")["cs"]),
                                          tmp_path, headers, "FMI2_FUNCTION_PREFIX")
    assert all(hasattr(lib, f"{p}fmi2Instantiate") and hasattr(lib, f"{p}fmi2DoStep") for p in prefixes)
