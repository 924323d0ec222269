"""Bad input gives clear errors: corrupt FMUs, Modelica errors; failed builds leave earlier FMUs intact."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from export.errors import ExportError
from export.verify import check_fmu, open_fmu
from model import MODELICA_DIR
from test_fmu_support import without_first_output

PROJECT_DIR = Path(__file__).resolve().parent.parent


def run_export(*args, cwd=PROJECT_DIR):
    return subprocess.run([sys.executable, "-m", "export", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def rewrite_zip(src: Path, dst: Path, drop=(), replace=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename in drop:
                continue
            data = (replace or {}).get(item.filename, zin.read(item.filename))
            zout.writestr(item.filename, data)


def test_truncated_fmu(fmu_paths, tmp_path):
    bad = tmp_path / "truncated.fmu"
    data = fmu_paths["cs"].read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ExportError, match=r"truncated\.fmu: not a valid FMU: the file is not a readable zip"):
        open_fmu(bad)


def test_garbage_model_description(fmu_paths, tmp_path):
    bad = tmp_path / "garbage.fmu"
    rewrite_zip(fmu_paths["me"], bad, replace={"modelDescription.xml": b"<fmiModelDescription fmiVersion='3.0'><Mod"})
    with pytest.raises(ExportError, match=r"garbage\.fmu: not a valid FMU: modelDescription.xml is not well-formed"):
        check_fmu(bad)


def test_missing_model_description(fmu_paths, tmp_path):
    bad = tmp_path / "nomd.fmu"
    rewrite_zip(fmu_paths["cs"], bad, drop={"modelDescription.xml"})
    with pytest.raises(ExportError, match="modelDescription.xml is missing"):
        check_fmu(bad)


def test_missing_binary_is_a_problem(fmu_paths, tmp_path):
    bad = tmp_path / "nobin.fmu"
    rewrite_zip(fmu_paths["cs"], bad, drop={"binaries/linux64/LWR4PlusPitch_cs.so"})
    assert any("binaries/linux64/LWR4PlusPitch_cs.so is missing" in p for p in check_fmu(bad))


def test_each_interface_of_an_fmi2_fmu_is_checked(fmu_paths, tmp_path):
    """Both interfaces of the FMI 2.0 FMU: one whose <ModelExchange> names another binary, or whose binary lacks a
    Model Exchange function, is a problem of that interface (the Co-Simulation's checks pass on)."""
    with zipfile.ZipFile(fmu_paths["cs"]) as zf:
        xml = zf.read("modelDescription.xml").decode()
        so = zf.read("binaries/linux64/LWR4PlusPitch_cs.so")
    assert check_fmu(fmu_paths["cs"]) == []
    bad = tmp_path / "other_id.fmu"
    rewrite_zip(fmu_paths["cs"], bad, replace={"modelDescription.xml": re.sub(
        r'(<ModelExchange[^>]*modelIdentifier=)"LWR4PlusPitch_cs"', r'\1"LWR4PlusPitch_me2"', xml).encode()})
    problems = check_fmu(bad)
    assert "binary binaries/linux64/LWR4PlusPitch_me2.so is missing from the archive" in problems, problems
    # the symbol renamed in the binary (same length): fmi2GetDerivatives is gone
    assert so.count(b"fmi2GetDerivatives") >= 1
    bad = tmp_path / "no_derivatives.fmu"
    rewrite_zip(fmu_paths["cs"], bad, replace={"binaries/linux64/LWR4PlusPitch_cs.so":
                                                so.replace(b"fmi2GetDerivatives", b"fmi2GetDerivativeZ")})
    problems = check_fmu(bad)
    assert any("does not export fmi2GetDerivatives (<ModelExchange>)" in p for p in problems), problems
    assert not any("<CoSimulation>" in p for p in problems), problems


def test_nonstandard_variable_name_is_a_problem(fmu_paths, tmp_path):
    with zipfile.ZipFile(fmu_paths["me"]) as zf:
        xml = zf.read("modelDescription.xml").decode()
    bad = tmp_path / "badname.fmu"
    rewrite_zip(fmu_paths["me"], bad, replace={"modelDescription.xml": xml.replace('name="tau1"', 'name="__tau1__(x)"').encode()})
    problems = check_fmu(bad)
    assert any("__tau1__(x)" in p and "naming convention" in p for p in problems)



@pytest.mark.parametrize("kind, edit, expected", [
    # one variable removed by hand: the 1-based indices after it point one too far (fmpy: "list index out of range")
    ("cs", without_first_output,
     [r"<ModelStructure> Outputs \(modelDescription.xml line \d+\): ModelVariables index {n} is not a declared "
      r"variable \({n-1} declared\)", r"<ModelStructure> InitialUnknowns .*index {n} is not a declared variable"]),
    ("me", lambda xml: xml.replace('<Output valueReference="39" dependencies="1"/>',
                                   '<Output valueReference="999" dependencies="1 998"/>'),
     [r"<ModelStructure> Output .*: valueReference 999 is not a declared variable",
      r"<ModelStructure> does not list the outputs q1$"]),
    ("me", lambda xml: xml.replace('<Output valueReference="40" dependencies="2"/>',
                                   '<Output valueReference="40" dependencies="2 998"/>'),
     [r"<ModelStructure> Output .* of 'q2': dependencies 998 are not declared variables \(valueReference\)"]),
    ("me", lambda xml: re.sub(r'<Float64 causality="output"([^>]* name="q1" )', r'<Float64 causality="local"\1', xml),
     [r"<ModelStructure> Output .*: 'q1' is listed as an output but has causality 'local'"]),
    ("me", lambda xml: xml.replace('<ContinuousStateDerivative valueReference="52"',
                                   '<ContinuousStateDerivative valueReference="39"'),
     [r"<ModelStructure> ContinuousStateDerivative .*: 'q1' is listed as a derivative but declares no state"]),
], ids=["cs_variable_removed", "me_output_undeclared", "me_dependency_undeclared", "me_output_not_output",
        "me_derivative_not_derivative"])
def test_model_structure_that_contradicts_the_variables_is_a_problem(fmu_paths, tmp_path, kind, edit, expected):
    """check_fmu reads <ModelStructure> against <ModelVariables> itself (FMI 2.0 section 2.2.8, FMI 3.0 section
    2.4.8): each edit is named, with its line, among the problems (before, only fmpy's second opinion caught the
    first, as "fmpy: list index out of range", and none of the others)."""
    with zipfile.ZipFile(fmu_paths[kind]) as zf:
        xml = zf.read("modelDescription.xml").decode()
    edited = edit(xml)
    assert edited != xml, "the edit did not apply: the FMU's modelDescription.xml has changed"
    bad = tmp_path / f"structure_{kind}.fmu"
    rewrite_zip(fmu_paths[kind], bad, replace={"modelDescription.xml": edited.encode()})
    problems = [p for p in check_fmu(bad) if p.startswith("<ModelStructure>")]
    n = xml.count("<ScalarVariable ")       # FMI 2.0: the last index, which points past the list after a removal
    for pattern in (e.replace("{n-1}", str(n - 1)).replace("{n}", str(n)) for e in expected):
        assert any(re.search(pattern, p) for p in problems), (pattern, problems)


def test_cli_check_corrupt_fmu(fmu_paths, tmp_path):
    bad = tmp_path / "corrupt.fmu"
    bad.write_bytes(b"PK\x03\x04 this is not a zip archive")
    proc = run_export("--check", bad)
    assert proc.returncode == 2
    assert "corrupt.fmu: not a valid FMU" in proc.stderr
    assert "Traceback" not in proc.stderr
    # a folder given as the FMU (it had said "no such FMU file"): named as a folder, with the FMUs it holds
    proc = run_export("--check", tmp_path)
    assert proc.returncode == 2 and f"{tmp_path}: a folder, not an FMU file (it holds corrupt.fmu)" in proc.stderr


def test_cli_check_an_fmu_whose_compressed_data_is_corrupt(fmu_paths, tmp_path):
    """16 bytes flipped inside the deflated modelDescription.xml: zipfile's testzip raised zlib.error there (exit 1,
    a traceback) before any CRC was compared; now a message and exit 2, as for a corrupt binary."""
    import zipfile

    with zipfile.ZipFile(fmu_paths["cs"]) as z:
        info = z.getinfo("modelDescription.xml")
        assert info.compress_type == zipfile.ZIP_DEFLATED
    data = bytearray(fmu_paths["cs"].read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    middle = start + info.compress_size // 2
    data[middle:middle + 16] = bytes(b ^ 0xA5 for b in data[middle:middle + 16])
    bad = tmp_path / "deflate.fmu"
    bad.write_bytes(bytes(data))
    proc = run_export("--check", bad)
    assert proc.returncode == 2 and "deflate.fmu: not a valid FMU: " in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("kind, code", [("cs", 143), ("cs", 130), ("me", 143)])
def test_an_interrupted_export_leaves_no_build_folder_nor_its_compiler(tmp_path, kind, code):
    """SIGTERM ended the export at once: its .build-* folder, the new --out folder and gcc's cc1 stayed behind;
    Ctrl-C gave a traceback. Now both end it as an interrupt during the C compile, with nothing of the build left
    (the ME FMU's compile is CasADi's, whose system() call ignores SIGINT: a SIGTERM ends the export after it)."""
    import signal
    import time

    out = tmp_path / "new"
    # SIGINT as a terminal's Ctrl-C finds it: a test run in the background (nohup, a CI job's shell) ignores it,
    # and a Python started with SIGINT ignored installs no KeyboardInterrupt handler
    proc = subprocess.Popen([sys.executable, "-m", "export", "--out", str(out), "--kinds", kind], cwd=PROJECT_DIR,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # until the compiler runs (a process whose parent is the export, or its child), then interrupt it
    deadline, compiling = time.monotonic() + 120, False
    while time.monotonic() < deadline and proc.poll() is None and not compiling:
        time.sleep(0.05)
        compiling = subprocess.run(["pgrep", "-f", f"{out}/.build-.*work_{kind}"], capture_output=True).returncode == 0
    assert compiling and proc.poll() is None, "the export ended before its compiler ran"
    proc.send_signal(signal.SIGTERM if code == 143 else signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "Traceback" not in err and "could not export" not in err, err
    assert err.strip() == "export: interrupted; nothing was written", err      # one line, for SIGTERM too
    assert not out.exists()
    time.sleep(0.5)
    assert subprocess.run(["pgrep", "-f", f"{out}/.build-"], capture_output=True).returncode == 1, "compiler left"


def test_cli_check_good_fmus(fmu_paths):
    proc = run_export("--check", fmu_paths["me"], fmu_paths["cs"])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count(": ok") == 2


@pytest.fixture
def broken_modelica(tmp_path):
    """A copy of the Modelica package with a syntax error on a known line."""
    src = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, src)
    path = src / "LWRPitch" / "ElasticJoint.mo"
    lines = path.read_text().splitlines()
    line_no = next(i for i, ln in enumerate(lines) if "parameter" in ln) + 1
    lines[line_no - 1] = "  parameter Real Ks(unit=\"N.m/rad\") = ;"
    path.write_text("\n".join(lines) + "\n")
    return src, path, line_no


def test_modelica_syntax_error_names_file_and_line_and_keeps_old_fmus(broken_modelica, tmp_path):
    src, path, line_no = broken_modelica
    out = tmp_path / "fmus"
    out.mkdir()
    old = out / "LWR4PlusPitch_cs.fmu"
    old.write_bytes(b"previous build")
    proc = run_export("--model", "LWRPitch.LWR4PlusPitch", "--modelica-dir", src, "--out", out)
    assert proc.returncode == 2
    assert f"{path}:{line_no}" in proc.stderr
    assert "syntax error" in proc.stderr.lower()
    assert "Traceback" not in proc.stderr
    assert old.read_bytes() == b"previous build"
    assert sorted(p.name for p in out.iterdir()) == ["LWR4PlusPitch_cs.fmu"]


def test_unknown_model_is_a_modelica_error(tmp_path):
    proc = run_export("--model", "LWRPitch.NoSuchModel", "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert "NoSuchModel" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_unsupported_construct_is_a_clear_error(tmp_path):
    """An implicit equation nonlinear in der(x) is unsupported: exit 2 naming the file, no traceback."""
    src = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, src)
    path = src / "LWRPitch" / "TwoLinkElasticElbow.mo"
    text = path.read_text()
    assert "equation" in text
    path.write_text(text.replace("equation", "  Real bad_state;\nequation\n  der(bad_state) = bad_state*bad_state + der(bad_state)^2;", 1))
    proc = run_export("--model", "LWRPitch.TwoLinkElasticElbow", "--modelica-dir", src, "--out", tmp_path / "out")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert str(path) in proc.stderr and "Traceback" not in proc.stderr
    # the refusal of that equation, not another error of the edited file (model/plant.py _solve_linear_block)
    assert re.search(r"determine der\(bad_state\) are nonlinear in them", proc.stderr), proc.stderr


def test_failed_build_leaves_no_partial_files(tmp_path, monkeypatch):
    """An error in the middle of a build (after the ME FMU is done) installs nothing and cleans up."""
    import export.build as build

    out = tmp_path / "fmus"

    def broken_cs(plant, work_dir, fmu_path):
        Path(fmu_path).write_bytes(b"half-written")
        raise ExportError(f"{fmu_path}: simulated compiler failure")

    monkeypatch.setattr(build, "build_cs_fmu", broken_cs)
    with pytest.raises(ExportError, match="simulated compiler failure"):
        build.build_fmus("LWRPitch.TwoLinkElasticElbow", out)
    assert not out.exists()  # not even the output directory the build created


# --- a binary cut short, a model description of another build --------------------------------------------------
BINARY = {"cs": "binaries/linux64/LWR4PlusPitch_cs.so", "me": "binaries/x86_64-linux/LWR4PlusPitch_me.so"}


def with_binary_cut(src: Path, dst: Path, kind: str, length: int) -> Path:
    with zipfile.ZipFile(src) as zf:
        data = zf.read(BINARY[kind])
    rewrite_zip(src, dst, replace={BINARY[kind]: data[:length]})
    return dst


def with_other_token(src: Path, dst: Path) -> Path:
    """The FMU with the guid (FMI 3.0: instantiationToken) of another build in its modelDescription.xml."""
    import re

    with zipfile.ZipFile(src) as zf:
        xml = zf.read("modelDescription.xml").decode()
    xml, n = re.subn(r'\b(guid|instantiationToken)="[^"]*"', r'\1="{00000000-0000-0000-0000-000000000000}"', xml)
    assert n == 1
    rewrite_zip(src, dst, replace={"modelDescription.xml": xml.encode()})
    return dst


def test_elf_truncation_is_measured_against_its_own_headers(fmu_paths, tmp_path):
    from export.binary import truncation

    with zipfile.ZipFile(fmu_paths["cs"]) as zf:
        data = zf.read(BINARY["cs"])
    so = tmp_path / "lib.so"
    so.write_bytes(data)
    assert truncation(so) is None
    for length in (40, 3000, 26036, len(data) // 2, len(data) - 1):
        so.write_bytes(data[:length])
        assert truncation(so) and f"the file has {length} bytes" in truncation(so), length
    for other in (b"", b"\x7fEL", b"MZ\x90\x00 a PE file, not checked"):  # left to dlopen, which refuses them
        so.write_bytes(other)
        assert truncation(so) is None


@pytest.mark.parametrize("kind", ["cs", "me"])
@pytest.mark.parametrize("length", [3000, 26036])
def test_cli_check_refuses_a_truncated_binary_before_loading_it(fmu_paths, tmp_path, kind, length):
    # dlopen maps a cut ELF file by its headers and dies of SIGBUS (exit 135, no message) on the missing pages
    bad = with_binary_cut(fmu_paths[kind], tmp_path / "halfso.fmu", kind, length)
    proc = run_export("--check", bad)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert f"{bad}: 1 problem(s)" in proc.stdout
    assert f"binary {BINARY[kind]} is truncated (the file has {length} bytes" in proc.stdout


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_cli_check_instantiates_and_refuses_a_guid_of_another_build(fmu_paths, tmp_path, kind):
    bad = with_other_token(fmu_paths[kind], tmp_path / "otherguid.fmu")
    proc = run_export("--check", bad)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    token = "guid" if kind == "cs" else "instantiationToken"
    assert f"with the {token} {{00000000-0000-0000-0000-000000000000}} of modelDescription.xml returns no instance" \
        in proc.stdout
    assert f"[ERROR] LWRPitch.LWR4PlusPitch: {'GUID' if kind == 'cs' else 'instantiationToken'} does not match " \
        "this binary" in proc.stdout


def test_check_leaves_no_extracted_copy(fmu_paths, tmp_path, monkeypatch):
    import tempfile

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    cases = [with_other_token(fmu_paths["cs"], tmp_path / "guid.fmu"),
             with_binary_cut(fmu_paths["cs"], tmp_path / "half.fmu", "cs", 3000),
             with_binary_cut(fmu_paths["me"], tmp_path / "empty.fmu", "me", 0)]
    for path in cases:
        assert check_fmu(path), path
        assert list(scratch.iterdir()) == [], path
    assert check_fmu(fmu_paths["me"]) == [] and list(scratch.iterdir()) == []


# --- paths and Modelica sources that cannot be used -------------------------------------------------------------
def test_out_that_cannot_be_a_directory_is_refused_before_any_build_work(tmp_path, monkeypatch):
    import export.build as build
    from export.errors import InputError

    def no_build(*args, **kw):
        raise AssertionError("build work started")

    monkeypatch.setattr(build, "load_plant", no_build)
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    cases = [(a_file, "is a file"), (a_file / "fmus", f"is under {a_file}, which is a file")]
    if Path("/proc/self").is_dir():  # nothing can be created in /proc, not even by root
        cases.append((Path("/proc/fmus-test"), "cannot create /proc/fmus-test"))
    for out, message in cases:
        with pytest.raises(InputError, match=re.escape(message)):
            build.build_fmus("LWRPitch.LWR4PlusPitch", out)
    assert a_file.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_cli_out_that_is_a_file(tmp_path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    for out in (a_file, a_file / "sub" / "fmus"):
        proc = run_export("--out", out)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith(f"error: --out {out}") and "Traceback" not in proc.stderr
    assert a_file.read_text() == "mine"


def test_cli_modelica_dir_that_does_not_exist(tmp_path):
    proc = run_export("--modelica-dir", tmp_path / "nonexistent", "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert f"--modelica-dir {tmp_path / 'nonexistent'}: directory does not exist" in proc.stderr
    assert "not defined in any .mo file" not in proc.stderr and not (tmp_path / "out").exists()


def modified_modelica(tmp_path, old: str, new: str, file: str = "LWR4PlusPitch.mo") -> tuple[Path, Path]:
    src = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, src)
    path = src / "LWRPitch" / file
    text = path.read_text()
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new))
    return src, path


def test_parameter_default_below_its_min_is_named(tmp_path):
    # a negative rotor inertia failed the translation's structural check first: "not Lagrange's equations"
    src, path = modified_modelica(tmp_path, 'Jr1(unit="kg.m2", min=0) = 2.0', 'Jr1(unit="kg.m2", min=0) = -2.0')
    proc = run_export("--modelica-dir", src, "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert f"{path}: parameter 'Jr1' = -2 is outside its declared range [0, inf]" in proc.stderr, proc.stderr
    assert "Lagrange" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("unit, message", [
    ("", "output 'zd' has no unit: every FMU variable needs one"),
    ('(unit="furlong/s")', "output 'zd': unit 'furlong/s': unknown unit symbol 'furlong'"),
])
def test_variable_without_a_unit_the_fmus_can_declare_is_refused(tmp_path, unit, message):
    # the README promises a unit for every variable; one declared without was exported without, exit 0
    src, path = modified_modelica(tmp_path, 'output Real zd(unit="m/s")', f"output Real zd{unit}")
    proc = run_export("--modelica-dir", src, "--out", tmp_path / "out")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"{path}: {message}" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_cli_check_names_an_xml_that_does_not_describe_its_binary(fmu_paths, tmp_path, kind):
    """modelDescription.xml edited after the export, the value references of the outputs x and z swapped: the FMU
    still validates and instantiates, and --check had said "ok". Read at its plant record's probe points through
    its names, its x is the binary's z: named, exit 2 (the co-simulation refuses such an FMU too)."""
    import re

    def swapped(md: str) -> str:
        # each element's valueReference attribute, wherever it stands among the attributes (FMI 2.0 and 3.0 order
        # them differently)
        elements = {n: re.search(rf'<\w+ [^>]*\bname="{n}"[^>]*>', md).group(0) for n in ("x", "z")}
        refs = {n: re.search(r'valueReference="(\d+)"', e).group(1) for n, e in elements.items()}
        for n, other in (("x", "z"), ("z", "x")):
            md = md.replace(elements[n], elements[n].replace(f'valueReference="{refs[n]}"',
                                                             f'valueReference="{refs[other]}"'), 1)
        return md

    good = run_export("--check", fmu_paths[kind])
    assert good.returncode == 0 and "ok" in good.stdout, good.stdout + good.stderr
    bad = tmp_path / fmu_paths[kind].name
    with zipfile.ZipFile(fmu_paths[kind]) as z:
        text = z.read("modelDescription.xml").decode()
    rewrite_zip(fmu_paths[kind], bad, replace={"modelDescription.xml": swapped(text).encode()})
    proc = run_export("--check", bad)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "modelDescription.xml does not describe its binary: x at probe point" in proc.stdout, proc.stdout
    assert "in the binary, read through modelDescription.xml's names and value references" in proc.stdout
