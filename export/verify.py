"""Standardness checks of a built FMU, independent of fmpy's own reader.

Input: path of an .fmu (FMI 2.0 or 3.0).
Output: `check_fmu(path)` returns a list of problems (empty = standard), and
`open_fmu(path)` raises `ExportError` with one clear paragraph for an FMU
that is not even readable (not a zip, no modelDescription.xml, broken XML).

Checks, each implemented here from the FMI specification rather than taken
from fmpy:
- modelDescription.xml (and FMI 3.0 buildDescription.xml) validate against
  the official FMI XSD schemas (the copies shipped with fmpy/schema);
- every variable name follows the 'structured' naming convention grammar
  (FMI 2.0 section 2.2.9, FMI 3.0 section 2.4.7.5): identifiers, array
  indices [i,j], dotted components, der(name[,order]);
- names and value references are unique, every unit is defined in
  <UnitDefinitions>, states are initial="exact" with a start value, every
  parameter is tunable and has a start value;
- <ModelStructure> refers only to declared variables (FMI 2.0: 1-based
  ModelVariables indices, FMI 3.0: value references), its dependencies too,
  lists every output and only outputs, and its derivatives are derivatives
  (FMI 2.0 section 2.2.8, FMI 3.0 section 2.4.8);
- the binary for this platform exists in the archive, is not truncated
  (`binary.truncation`: checked before it is loaded, since dlopen of a cut
  ELF file dies of SIGBUS), exports the FMI functions of its interface type,
  and instantiates with the guid (FMI 3.0: instantiationToken) of
  modelDescription.xml: a binary of another build refuses it, and the
  instance is freed again.
- no archive entry unpacks world-writable (`archive.permission_problems`).
Then fmpy's `validate_fmu` is run as a second opinion, and an FMU that carries the project's plant record is
evaluated at its probe points through its XML's names (`record_problems`): an XML edited after the export, whose
value references no longer name what the binary computes, is named.
"""
from __future__ import annotations

import ctypes
import re
import tempfile
import zipfile
import zlib
from pathlib import Path

import fmpy
from lxml import etree

from .archive import permission_problems
from .binary import platform_binary, restored_cwd, truncation
from .errors import ExportError

SCHEMA_DIR = Path(fmpy.__file__).resolve().parent / "schema"

_BNAME = r"[A-Za-z_][A-Za-z0-9_]*"
_INDEX = r"\[\d+(?:,\d+)*\]"
_IDENT = rf"{_BNAME}(?:{_INDEX})?(?:\.{_BNAME}(?:{_INDEX})?)*"
STRUCTURED_NAME = re.compile(rf"^(?:{_IDENT}|der\({_IDENT}(?:,\d+)?\))$")

FMI2_COMMON_FUNCTIONS = [
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate",
    "fmi2FreeFMUstate", "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative",
]
FMI2_CS_FUNCTIONS = FMI2_COMMON_FUNCTIONS + [
    "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives",
    "fmi2DoStep", "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus",
    "fmi2GetBooleanStatus", "fmi2GetStringStatus",
]
FMI2_ME_FUNCTIONS = FMI2_COMMON_FUNCTIONS + [
    "fmi2EnterEventMode", "fmi2NewDiscreteStates", "fmi2EnterContinuousTimeMode", "fmi2CompletedIntegratorStep",
    "fmi2SetTime", "fmi2SetContinuousStates", "fmi2GetDerivatives", "fmi2GetEventIndicators",
    "fmi2GetContinuousStates", "fmi2GetNominalsOfContinuousStates",
]
FMI3_ME_FUNCTIONS = [
    "fmi3GetVersion", "fmi3SetDebugLogging", "fmi3InstantiateModelExchange", "fmi3FreeInstance",
    "fmi3EnterInitializationMode", "fmi3ExitInitializationMode", "fmi3EnterEventMode", "fmi3Terminate",
    "fmi3Reset", "fmi3GetFloat64", "fmi3SetFloat64", "fmi3EnterContinuousTimeMode",
    "fmi3CompletedIntegratorStep", "fmi3SetTime", "fmi3SetContinuousStates", "fmi3GetContinuousStateDerivatives",
    "fmi3GetEventIndicators", "fmi3GetContinuousStates", "fmi3GetNominalsOfContinuousStates",
    "fmi3GetNumberOfEventIndicators", "fmi3GetNumberOfContinuousStates", "fmi3UpdateDiscreteStates",
]


def open_fmu(path: Path) -> tuple[zipfile.ZipFile, etree._Element]:
    """The archive and the parsed modelDescription.xml, or ExportError naming the file and the defect."""
    path = Path(path)
    if path.is_dir():       # it had said "no such FMU file"
        held = sorted(f.name for f in path.glob("*.fmu"))
        raise ExportError(f"{path}: a folder, not an FMU file" + (f" (it holds {', '.join(held)})" if held else ""))
    if not path.is_file():
        raise ExportError(f"{path}: no such FMU file")
    try:
        zf = zipfile.ZipFile(path)
        bad = zf.testzip()
    except zlib.error as exc:   # a member's compressed data corrupt before its CRC is reached (testzip raises it)
        raise ExportError(f"{path}: not a valid FMU: an archive member's compressed data is corrupt ({exc})") from None
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ExportError(f"{path}: not a valid FMU: the file is not a readable zip archive ({exc})") from None
    if bad is not None:
        raise ExportError(f"{path}: not a valid FMU: archive member '{bad}' is corrupt (CRC mismatch)")
    if "modelDescription.xml" not in zf.namelist():
        raise ExportError(f"{path}: not a valid FMU: modelDescription.xml is missing from the archive")
    try:
        root = etree.fromstring(zf.read("modelDescription.xml"))
    except etree.XMLSyntaxError as exc:
        raise ExportError(f"{path}: not a valid FMU: modelDescription.xml is not well-formed XML ({exc})") from None
    if root.tag != "fmiModelDescription" or root.get("fmiVersion") not in ("2.0", "3.0"):
        declared = (f"declares fmiVersion {root.get('fmiVersion')!r}" if root.tag == "fmiModelDescription"
                    else f"has the root element <{root.tag}>")
        raise ExportError(f"{path}: not a valid FMU: its modelDescription.xml {declared}, not an FMI 2.0 or 3.0 "
                          "model description")
    return zf, root


def _schema_problems(root: etree._Element, xsd: Path, what: str) -> list[str]:
    schema = etree.XMLSchema(etree.parse(str(xsd)))
    if schema.validate(root):
        return []
    return [f"{what}: schema {xsd.name}: line {e.line}: {e.message}" for e in schema.error_log]


def _variables(root: etree._Element, version: str) -> list[dict]:
    """name, vr, causality, variability, initial, start, unit, derivative (FMI 2.0 or 3.0 layout)."""
    out = []
    for el in root.find("ModelVariables"):
        if not isinstance(el.tag, str):
            continue
        if version == "2.0":
            typed = next((c for c in el if isinstance(c.tag, str)), None)
            get = lambda k, el=el, typed=typed: el.get(k) if el.get(k) is not None else (typed.get(k) if typed is not None else None)
        else:
            get = el.get
        out.append(dict(name=el.get("name"), vr=el.get("valueReference"), causality=el.get("causality", "local"),
                        variability=get("variability"), initial=get("initial"), start=get("start"),
                        unit=get("unit"), derivative=get("derivative"), sourceline=el.sourceline))
    return out


def structure_problems(root: etree._Element, variables: list[dict] | None = None) -> list[str]:
    """What <ModelStructure> of the model description `root` (open_fmu's) gets wrong about its variables (module
    doc; `variables` as _variables reads them, read here if not given). Why: fmpy reads its references as indices
    into the variable list, so a variable removed by hand made it fail with a bare IndexError; the co-simulation
    names these when fmpy cannot read an FMU."""
    version = root.get("fmiVersion")
    if variables is None:
        variables = _variables(root, version)
    if version == "2.0":
        groups = {"Outputs": "ModelStructure/Outputs/Unknown", "Derivatives": "ModelStructure/Derivatives/Unknown",
                  "InitialUnknowns": "ModelStructure/InitialUnknowns/Unknown"}
        ref = "index"
        by_ref = {str(i): v for i, v in enumerate(variables, start=1)}
    else:
        groups = {"Output": "ModelStructure/Output", "ContinuousStateDerivative": "ModelStructure/ContinuousStateDerivative",
                  "InitialUnknown": "ModelStructure/InitialUnknown", "EventIndicator": "ModelStructure/EventIndicator"}
        ref = "valueReference"
        by_ref = {v["vr"]: v for v in variables}
    what = "ModelVariables index" if version == "2.0" else "valueReference"
    problems, listed_outputs = [], []
    for group, xpath in groups.items():
        for el in root.iterfind(xpath):
            where = f"<ModelStructure> {group} (modelDescription.xml line {el.sourceline})"
            key = el.get(ref)
            var = by_ref.get(key)
            if var is None:
                problems.append(f"{where}: {what} {key} is not a declared variable ({len(variables)} declared)")
                continue
            undeclared = [d for d in (el.get("dependencies") or "").split() if d not in by_ref]
            if undeclared:
                problems.append(f"{where} of '{var['name']}': dependencies {' '.join(undeclared)} are not declared "
                                f"variables ({what})")
            if group.startswith("Output"):
                listed_outputs.append(var["name"])
                if var["causality"] != "output":
                    problems.append(f"{where}: '{var['name']}' is listed as an output but has causality "
                                    f"'{var['causality']}'")
            if group in ("Derivatives", "ContinuousStateDerivative") and var["derivative"] is None:
                problems.append(f"{where}: '{var['name']}' is listed as a derivative but declares no state "
                                "(no derivative attribute)")
    unlisted = [v["name"] for v in variables if v["causality"] == "output" and v["name"] not in listed_outputs]
    if unlisted:
        problems.append(f"<ModelStructure> does not list the outputs {', '.join(unlisted)}")
    return problems


def check_fmu(path: Path) -> list[str]:
    """All standardness problems of the FMU at `path` (empty list = none)."""
    from fmpy.validation import validate_fmu

    path = Path(path)
    zf, root = open_fmu(path)
    version = root.get("fmiVersion")
    problems: list[str] = []
    sub = "fmi2" if version == "2.0" else "fmi3"
    problems += _schema_problems(root, SCHEMA_DIR / sub / f"{sub}ModelDescription.xsd", "modelDescription.xml")
    if version == "3.0" and "sources/buildDescription.xml" in zf.namelist():
        build = etree.fromstring(zf.read("sources/buildDescription.xml"))
        problems += _schema_problems(build, SCHEMA_DIR / "fmi3" / "fmi3BuildDescription.xsd", "buildDescription.xml")

    variables = _variables(root, version)
    problems += structure_problems(root, variables)
    if root.get("variableNamingConvention") != "structured":
        problems.append("variableNamingConvention is not 'structured'")
    units = {u.get("name") for u in root.iterfind("UnitDefinitions/Unit")}
    seen_names, seen_vrs = set(), set()
    states = set()
    for v in variables:
        if v["derivative"] is not None:
            states.add(int(v["derivative"]))
    for i, v in enumerate(variables, start=1):
        where = f"variable '{v['name']}' (modelDescription.xml line {v['sourceline']})"
        if not STRUCTURED_NAME.match(v["name"] or ""):
            problems.append(f"{where}: name violates the structured naming convention")
        if v["name"] in seen_names:
            problems.append(f"{where}: duplicate name")
        if v["vr"] in seen_vrs:
            problems.append(f"{where}: duplicate valueReference {v['vr']}")
        seen_names.add(v["name"])
        seen_vrs.add(v["vr"])
        if v["unit"] and v["unit"] not in units:
            problems.append(f"{where}: unit '{v['unit']}' is not in UnitDefinitions")
        if v["causality"] == "parameter":
            if v["variability"] != "tunable":
                problems.append(f"{where}: parameter is not tunable")
            if v["start"] is None:
                problems.append(f"{where}: parameter has no start value")
        # FMI 2.0 refers to states by ModelVariables index, FMI 3.0 by valueReference
        key = i if version == "2.0" else int(v["vr"])
        if key in states and (v["initial"] != "exact" or v["start"] is None):
            problems.append(f"{where}: state must have initial='exact' and a start value")

    # each interface the FMU declares: its binary, its functions, one instance of it (FMI 2.0 may declare both,
    # in one binary when they share the modelIdentifier)
    tables = ({"ModelExchange": FMI2_ME_FUNCTIONS, "CoSimulation": FMI2_CS_FUNCTIONS} if version == "2.0"
              else {"ModelExchange": FMI3_ME_FUNCTIONS})
    interfaces: dict[str, list[tuple[str, list[str]]]] = {}
    for tag, functions in tables.items():
        el = root.find(tag)
        if el is not None:
            interfaces.setdefault(el.get("modelIdentifier"), []).append((tag, functions))
    if not interfaces:
        problems.append(f"declares none of {' or '.join(f'<{t}>' for t in tables)}, the interfaces checked here")
    for ident, kinds in interfaces.items():
        problems += _binary_problems(zf, root, version, ident, kinds)
    problems += permission_problems(zf)
    zf.close()
    problems += [f"fmpy: {p}" for p in validate_fmu(str(path))]
    if not problems:    # a binary that loads, instantiates and is standard: does its XML describe it?
        problems += record_problems(path, root)
    return problems


def record_problems(path: Path, root: etree._Element) -> list[str]:
    """An FMU that carries a plant record (export/plant_record.py: the project's own) evaluated at the record's
    probe points through its modelDescription.xml's names and value references, by its Model Exchange interface:
    its derivatives and outputs must be the record's (model/provenance.py's tolerance). An XML edited after the
    export (two value references swapped) still validates and instantiates, and had been "ok" here while its
    binary computed other variables under those names. [] for an FMU without a record or a Model Exchange
    interface (nothing to compare against)."""
    import numpy as np
    from fmpy import extract, instantiate_fmu, read_model_description

    from model.provenance import probe_value_differences

    from .plant_record import read_record

    try:
        record = read_record(root)
    except ValueError as exc:
        return [f"plant record: {exc}"]
    if record is None or root.find("ModelExchange") is None:
        return []
    probe = record.get("probe") or {}
    try:
        states, inputs, outputs = probe["states"], probe["inputs"], probe["outputs"]
        x, u, xdot, y = (np.array(probe[k], dtype=float) for k in ("x", "u", "xdot", "y"))
        params = {str(k): float(v) for k, v in probe["parameters"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        return [f"plant record: its probe is malformed ({exc!r})"]
    if not len(x):
        return []
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    missing = [n for n in [*states, *inputs, *outputs, *params, *(f"der({s})" for s in states)] if n not in vr]
    if missing:
        return [f"modelDescription.xml lacks the variables {', '.join(missing[:5])} of its plant record"]
    fmi3 = md.fmiVersion.startswith("3")
    unzipdir = extract(str(path))
    got_xdot, got_y = np.zeros_like(xdot), np.zeros_like(y)
    try:
        with restored_cwd():
            fmu = instantiate_fmu(unzipdir, md, fmi_type="ModelExchange")
        get, put = (fmu.getFloat64, fmu.setFloat64) if fmi3 else (fmu.getReal, fmu.setReal)
        try:
            for r in range(len(x)):
                if r:
                    fmu.reset()
                if not fmi3:
                    fmu.setupExperiment(startTime=0.0)
                fmu.enterInitializationMode()
                put([vr[n] for n in params], list(params.values()))
                put([vr[n] for n in states], list(x[r]))
                put([vr[n] for n in inputs], list(u[r]))
                fmu.exitInitializationMode()
                got_xdot[r] = get([vr[f"der({n})"] for n in states])
                got_y[r] = get([vr[n] for n in outputs])
        finally:
            fmu.freeInstance()
    except Exception as exc:  # noqa: BLE001 - fmpy raises its own exceptions for a failed call
        return [f"evaluating it at its plant record's probe points failed: {exc}"]
    finally:
        import shutil

        shutil.rmtree(unzipdir, ignore_errors=True)
    # "the model": the FMU's own plant record (what it was exported from)
    of = "the binary, read through modelDescription.xml's names and value references"
    found = [probe_value_differences(xdot, got_xdot, states, "state derivatives", of),
             probe_value_differences(y, got_y, outputs, "outputs", of)]
    return [f"modelDescription.xml does not describe its binary: {d}" for d in found if d]


def _binary_problems(zf: zipfile.ZipFile, root: etree._Element, version: str, ident: str,
                     kinds: list[tuple[str, list[str]]]) -> list[str]:
    """The binary of `ident` for this platform: in the archive, not truncated, loadable, exporting the functions of
    each interface in `kinds` ((tag, function names)), and instantiable as each."""
    binary = platform_binary(version, ident)
    if binary not in zf.namelist():
        return [f"binary {binary} is missing from the archive"]
    # the whole FMU, as an importer sees it (resources/ included); removed on every path
    with tempfile.TemporaryDirectory(prefix="fmu-check-") as tmp:
        zf.extractall(tmp)
        so = Path(tmp) / binary
        defect = truncation(so)
        if defect:
            return [f"binary {binary} is truncated ({defect}); not loaded"]
        try:
            lib = ctypes.CDLL(str(so))
        except OSError as exc:
            return [f"{binary} cannot be loaded: {exc}"]
        problems = []
        for tag, functions in kinds:
            missing = [f for f in functions if not hasattr(lib, f)]
            if missing:
                problems.append(f"{binary} does not export {', '.join(missing)} (<{tag}>)")
            else:
                problems += _instantiation_problems(Path(tmp), so, root, ident, tag)
        return problems


def _instantiation_problems(unzipdir: Path, so: Path, root: etree._Element, ident: str,
                            tag: str = "ModelExchange") -> list[str]:
    """Instantiate the FMU with fmpy as an importer does, as the interface `tag` (FMI 2.0: "ModelExchange" or
    "CoSimulation"), with the guid (FMI 3.0: instantiationToken) of its modelDescription.xml, and free it again:
    [] if that works, else the problem with the FMU's own log messages (e.g. that the guid is not the binary's)."""
    import contextlib
    import io

    if root.get("fmiVersion") == "2.0":
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        token_name, token = "guid", root.get("guid")
        call = f"fmi2Instantiate ({'fmi2ModelExchange' if tag == 'ModelExchange' else 'fmi2CoSimulation'})"
        with restored_cwd():
            fmu = (FMU2Model if tag == "ModelExchange" else FMU2Slave)(
                guid=token, unzipDirectory=str(unzipdir), modelIdentifier=ident, libraryPath=str(so),
                instanceName="check")
    else:
        from fmpy.fmi3 import FMU3Model

        token_name, token, call = "instantiationToken", root.get("instantiationToken"), "fmi3InstantiateModelExchange"
        with restored_cwd():
            fmu = FMU3Model(guid=token, unzipDirectory=str(unzipdir), modelIdentifier=ident, instanceName="check")
    # fmpy's default loggers print the FMU's messages (its FMI 2.0 logger proxy formats the printf-style
    # arguments, which ctypes cannot, and is process-wide: a logger of our own must not replace it)
    log = io.StringIO()
    try:
        with contextlib.redirect_stdout(log):
            fmu.instantiate()
    except Exception:  # noqa: BLE001 - fmpy raises a bare Exception when the FMU returns no instance
        fmu.freeLibrary()  # no instance to free: fmiFreeInstance(NULL) is not safe in every FMU
        said = "; ".join(line.strip() for line in log.getvalue().splitlines() if line.strip())
        return [f"{call} with the {token_name} {token} of modelDescription.xml returns no instance: "
                f"{said or 'the FMU logged no reason'}"]
    fmu.freeInstance()
    return []
