"""FMI 2.0 FMU of a `model.Plant`, Co-Simulation and Model Exchange: CasADi C code + a generic wrapper.

Input: a Plant (xdot = f(x, u, p), y = h(x, u, p), names/units/defaults),
a work directory, the target .fmu path.
Output: `<Model>_cs.fmu` (named for its Co-Simulation, which the master runs by default) with
- binaries/linux64/<id>.so  compiled by gcc from
    export/c/fmi2_wrapper.c  (generic FMI 2.0 wrapper for both interfaces, no model knowledge)
    <id>_casadi.c/.h        (CasADi code generator: one RK4 step, outputs+derivatives)
    fmu_model.h             (generated variable tables: names, kinds, value
                             references, start values, declared min/max, GUID)
- sources/ with the same files, so other platforms can rebuild it;
- modelDescription.xml (FMI 2.0): <ModelExchange> and <CoSimulation> with the same modelIdentifier (one
  binary), units, descriptions, the parameters' min/max
  (the Modelica declarations'; fmi2SetReal refuses a value outside), ModelStructure
  (Outputs, Derivatives, InitialUnknowns) from the Jacobian sparsity, a
  DefaultExperiment from the model's experiment annotation, and the plant record
  (export/plant_record.py: what the FMU was exported from).

Model Exchange is for importers that integrate themselves (FMPy's CVode, Simulink, OMSimulator, Dymola), and
FMI 2.0 tools without FMI 3.0; its equations are the same fmu_eval as the co-simulation's.
Co-Simulation integrator: classical RK4 with fixed internal step `rk4.h` (a tunable
parameter, default DEFAULT_STEP); inputs are held over a communication step.
Value-reference layout: [x | der(x) | u | p | rk4.h | y], in that order, so
the wrapper addresses each block by its offset.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import uuid
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import casadi as ca
import fmpy
from lxml import etree

from model.units import derivative_unit

from .archive import normalise_permissions
from .errors import ExportError
from .plant_record import record_annotation
from .structure import dependencies
from .units import unit_definitions

WRAPPER_C = Path(__file__).resolve().parent / "c" / "fmi2_wrapper.c"
FMPY_HEADERS = Path(fmpy.__file__).resolve().parent / "c-code"
STEP_PARAMETER = "rk4.h"
DEFAULT_STEP = 2.5e-4  # s; the wrist's elastic mode is ~45 Hz, RK4 is stable for omega*h < 2.8
PLATFORM = "linux64"


@dataclass(frozen=True)
class CsVariable:
    """One FMI 2.0 ScalarVariable of the CS FMU (vr = position in the layout)."""

    name: str
    vr: int
    kind: str  # 'state' | 'derivative' | 'input' | 'parameter' | 'output'
    start: float | None
    unit: str | None
    description: str
    derivative_of: int | None = None  # 1-based index of the state (for der(x))
    min: float | None = None          # the Modelica declaration's range (parameters), None if unbounded
    max: float | None = None


def variable_table(plant) -> list[CsVariable]:
    """All real variables in value-reference order [x | der(x) | u | p | rk4.h | y]."""
    table: list[CsVariable] = []

    def add(**kw):
        table.append(CsVariable(vr=len(table), **kw))

    for v in plant.states:
        add(name=v.name, kind="state", start=v.start, unit=v.unit, description=v.description)
    for i, v in enumerate(plant.states):
        add(name=f"der({v.name})", kind="derivative", start=None, unit=derivative_unit(v.unit),
            description=f"time derivative of {v.name}", derivative_of=i + 1)
    for v in plant.inputs:
        add(name=v.name, kind="input", start=0.0, unit=v.unit,
            description=f"{v.description} (held constant over a communication step)")
    for v in plant.parameters:
        add(name=v.name, kind="parameter", start=v.value, unit=v.unit, description=v.description,
            **v.declared_range())
    add(name=STEP_PARAMETER, kind="parameter", start=DEFAULT_STEP, unit="s", min=1e-9,
        description="Co-Simulation: internal fixed step of the explicit RK4 integrator; a communication step is "
                    "integrated as whole steps plus one shorter remainder step (no effect in Model Exchange)")
    for v in plant.outputs:
        add(name=v.name, kind="output", start=None, unit=v.unit, description=v.description)
    return table


def casadi_functions(plant, identifier: str) -> tuple[ca.Function, ca.Function, ca.Function]:
    """fmu_step(x, u, p, h) -> x_next (one classical RK4 step), fmu_eval(x, u, p) -> (y, xdot), and
    fmu_fwd(x, u, p, dx, du, dp) -> (dy, dxdot), the forward directional derivative of fmu_eval (CasADi's jtimes:
    fmi2GetDirectionalDerivative), named <identifier>_step, _eval and _fwd in the generated C (model_header maps
    the wrapper's names on them): two FMUs built from their sources into one program (static linking,
    FMI2_FUNCTION_PREFIX) had both defined fmu_step, fmu_eval and their helpers."""
    x, u, p = plant.x, plant.u, plant.p
    h = ca.SX.sym("h")
    f = plant.ode
    k1 = f(x, u, p)
    k2 = f(x + h / 2 * k1, u, p)
    k3 = f(x + h / 2 * k2, u, p)
    k4 = f(x + h * k3, u, p)
    x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function(f"{identifier}_step", [x, u, p, h], [x_next], ["x", "u", "p", "h"], ["x_next"])
    evaluate = ca.Function(f"{identifier}_eval", [x, u, p], [plant.y, plant.xdot], ["x", "u", "p"], ["y", "xdot"])
    dx, du, dp = (ca.SX.sym(name, v.shape[0]) for name, v in (("dx", x), ("du", u), ("dp", p)))
    known, seed = ca.vertcat(x, u, p), ca.vertcat(dx, du, dp)
    fwd = ca.Function(f"{identifier}_fwd", [x, u, p, dx, du, dp],
                      [ca.jtimes(plant.y, known, seed), ca.jtimes(plant.xdot, known, seed)],
                      ["x", "u", "p", "dx", "du", "dp"], ["dy", "dxdot"])
    return step, evaluate, fwd


def _c_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _c_bound(b: float | None, unbounded: str) -> str:
    return unbounded if b is None else repr(float(b))


def casadi_source(identifier: str) -> str:
    """The generated C file's name: its helpers are named after it (<identifier>_casadi_sq, ...)."""
    return f"{identifier}_casadi.c"


def model_header(plant, table: list[CsVariable], guid: str, identifier: str) -> str:
    """fmu_model.h: the variable tables the generic wrapper is compiled against, and the model's CasADi functions
    under the wrapper's names (fmu_step, fmu_eval and their _work)."""
    first = {kind: next(v.vr for v in table if v.kind == kind) for kind in ("state", "derivative", "input", "output")}
    p_first = next(v.vr for v in table if v.kind == "parameter")
    h_vr = next(v.vr for v in table if v.name == STEP_PARAMETER)
    kinds = {"state": "FMU_KIND_STATE", "derivative": "FMU_KIND_DERIVATIVE", "input": "FMU_KIND_INPUT",
             "parameter": "FMU_KIND_PARAMETER", "output": "FMU_KIND_OUTPUT"}
    lines = [
        f"/* Generated by export/fmi2_cs.py for {plant.name}; do not edit. */",
        "#ifndef FMU_MODEL_H", "#define FMU_MODEL_H", "#include <math.h>",
        f'#include "{casadi_source(identifier)[:-2]}.h"',
        *[f"#define fmu_{name} {identifier}_{name}" for name in ("step", "step_work", "eval", "eval_work", "fwd",
                                                                 "fwd_work")],
        f"#define FMU_MODEL_NAME {_c_string(plant.name)}",
        f"#define FMU_GUID {_c_string(guid)}",
        f"#define FMU_NVAR {len(table)}",
        f"#define FMU_NX {len(plant.states)}",
        f"#define FMU_NU {len(plant.inputs)}",
        f"#define FMU_NP {len(plant.parameters)}",
        f"#define FMU_NY {len(plant.outputs)}",
        "/* value-reference offsets of the blocks [x | der(x) | u | p | h | y] */",
        f"#define FMU_VR_X {first['state']}",
        f"#define FMU_VR_DX {first['derivative']}",
        f"#define FMU_VR_U {first['input']}",
        f"#define FMU_VR_P {p_first}",
        f"#define FMU_VR_H {h_vr}",
        f"#define FMU_VR_Y {first['output']}",
        "enum { FMU_KIND_STATE, FMU_KIND_DERIVATIVE, FMU_KIND_INPUT, FMU_KIND_PARAMETER, FMU_KIND_OUTPUT };",
        "static const char *const fmu_var_name[FMU_NVAR] = {",
        *[f"    {_c_string(v.name)}," for v in table],
        "};",
        "static const unsigned char fmu_var_kind[FMU_NVAR] = {",
        *[f"    {kinds[v.kind]}, /* {v.name} */" for v in table],
        "};",
        "static const double fmu_var_start[FMU_NVAR] = {",
        *[f"    {float(v.start or 0.0)!r}, /* {v.name} */" for v in table],
        "};",
        "/* the declared range (min=, max= of the Modelica source; the XML's min/max), checked by fmi2SetReal */",
        "static const double fmu_var_min[FMU_NVAR] = {",
        *[f"    {_c_bound(v.min, '-INFINITY')}, /* {v.name} */" for v in table],
        "};",
        "static const double fmu_var_max[FMU_NVAR] = {",
        *[f"    {_c_bound(v.max, 'INFINITY')}, /* {v.name} */" for v in table],
        "};",
        "#endif",
        "",
    ]
    # The wrapper relies on contiguous blocks; check it here rather than in C.
    expect = ["state"] * len(plant.states) + ["derivative"] * len(plant.states) + ["input"] * len(plant.inputs) \
        + ["parameter"] * (len(plant.parameters) + 1) + ["output"] * len(plant.outputs)
    if [v.kind for v in table] != expect:
        raise ExportError(f"{plant.name}: CS variable table is not in block order")
    return "\n".join(lines)


def model_description(plant, table: list[CsVariable], identifier: str, guid: str, sources: list[str]) -> bytes:
    """FMI 2.0 modelDescription.xml for the CS FMU."""
    root = etree.Element("fmiModelDescription", fmiVersion="2.0", modelName=plant.name, guid=guid,
                         description=f"{plant.name}: elastic-joint plant exported from Modelica via pymoca "
                                     "and CasADi; Model Exchange, and Co-Simulation with a fixed-step RK4 inside",
                         generationTool="longest-pitch export (CasADi code generation, generic FMI 2.0 wrapper)",
                         generationDateAndTime=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                         variableNamingConvention="structured", numberOfEventIndicators="0")
    common = dict(modelIdentifier=identifier, needsExecutionTool="false", canBeInstantiatedOnlyOncePerProcess="false",
                  canNotUseMemoryManagementFunctions="true", canGetAndSetFMUstate="true", canSerializeFMUstate="true",
                  providesDirectionalDerivative="true")
    # both interfaces in one binary (FMI 2.0 allows the same modelIdentifier): ModelExchange first, as the schema orders
    me = etree.SubElement(root, "ModelExchange", **common, completedIntegratorStepNotNeeded="true")
    cs = etree.SubElement(root, "CoSimulation", **common, canHandleVariableCommunicationStepSize="true",
                          canInterpolateInputs="false", maxOutputDerivativeOrder="0", canRunAsynchronuously="false")
    for interface in (me, cs):
        files = etree.SubElement(interface, "SourceFiles")
        for name in sources:
            if name.endswith(".c"):
                etree.SubElement(files, "File", name=name)
    root.append(unit_definitions([v.unit for v in table if v.unit]))
    cats = etree.SubElement(root, "LogCategories")
    etree.SubElement(cats, "Category", name="logStatusError", description="errors: wrong calls, failed evaluation, divergence")
    etree.SubElement(cats, "Category", name="logCalls", description="instantiation (with debug logging on)")
    exp = plant.experiment
    etree.SubElement(root, "DefaultExperiment", startTime=repr(exp["StartTime"]), stopTime=repr(exp["StopTime"]),
                     tolerance=repr(exp["Tolerance"]), stepSize=repr(exp["Interval"]))
    root.append(record_annotation(plant, "2.0"))    # what the FMU was exported from (export/plant_record.py)

    mv = etree.SubElement(root, "ModelVariables")
    attrs = {
        "state": dict(causality="local", variability="continuous", initial="exact"),
        "derivative": dict(causality="local", variability="continuous", initial="calculated"),
        "input": dict(causality="input", variability="continuous"),
        "parameter": dict(causality="parameter", variability="tunable", initial="exact"),
        "output": dict(causality="output", variability="continuous", initial="calculated"),
    }
    for v in table:
        sv = etree.SubElement(mv, "ScalarVariable", name=v.name, valueReference=str(v.vr),
                              description=v.description, **attrs[v.kind])
        real = etree.SubElement(sv, "Real")
        if v.unit:
            real.set("unit", v.unit)
        if v.derivative_of is not None:
            real.set("derivative", str(v.derivative_of))
        if v.start is not None:
            real.set("start", repr(float(v.start)))
        for bound in ("min", "max"):
            if getattr(v, bound) is not None:
                real.set(bound, repr(float(getattr(v, bound))))

    deps = dependencies(plant)
    index = {v.name: v.vr + 1 for v in table}  # FMI 2.0 refers to 1-based ModelVariables indices
    x_idx = [index[v.name] for v in plant.states]
    u_idx = [index[v.name] for v in plant.inputs]
    p_idx = [index[v.name] for v in plant.parameters]

    def dep(xs, us, ps=()):
        return " ".join(str(i) for i in sorted([x_idx[k] for k in xs] + [u_idx[k] for k in us] + [p_idx[k] for k in ps]))

    ms = etree.SubElement(root, "ModelStructure")
    outs = etree.SubElement(ms, "Outputs")
    for i, v in enumerate(plant.outputs):
        etree.SubElement(outs, "Unknown", index=str(index[v.name]), dependencies=dep(deps.y_x[i], deps.y_u[i]))
    ders = etree.SubElement(ms, "Derivatives")
    for i, v in enumerate(plant.states):
        etree.SubElement(ders, "Unknown", index=str(index[f"der({v.name})"]),
                         dependencies=dep(deps.xdot_x[i], deps.xdot_u[i]))
    # InitialUnknowns in ModelVariables order (derivatives precede outputs);
    # knowns at initialisation are the inputs and the exact states/parameters.
    init = etree.SubElement(ms, "InitialUnknowns")
    for i, v in enumerate(plant.states):
        etree.SubElement(init, "Unknown", index=str(index[f"der({v.name})"]),
                         dependencies=dep(deps.xdot_x[i], deps.xdot_u[i], deps.xdot_p[i]))
    for i, v in enumerate(plant.outputs):
        etree.SubElement(init, "Unknown", index=str(index[v.name]),
                         dependencies=dep(deps.y_x[i], deps.y_u[i], deps.y_p[i]))
    etree.indent(root, space="    ")
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)


def _compile(work: Path, sources: list[Path], out: Path) -> None:
    gcc = shutil.which("gcc")
    if gcc is None:
        raise ExportError("gcc not found on PATH; it is needed to compile the Co-Simulation FMU")
    out.parent.mkdir(parents=True, exist_ok=True)
    # only the FMI functions exported, and the wrapper's own calls (fmi2FreeInstance in fmi2Instantiate) bound to
    # its own definitions, as for the ME FMU (export/fmi3_me.py): another FMU loaded with RTLD_GLOBAL takes none
    cmd = [gcc, "-O2", "-std=c99", "-fPIC", "-shared", "-fvisibility=hidden", "-Wl,-Bsymbolic", "-Wall",
           "-Wno-unused-function", f"-I{FMPY_HEADERS}", f"-I{work}", *map(str, sources), "-o", str(out), "-lm"]
    # in a session of its own, so that an interrupt kills the compiler's whole group (cc1, as), not gcc alone
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, stderr = proc.communicate()
    except BaseException:
        with contextlib.suppress(ProcessLookupError):      # the group may be gone already (gcc had finished)
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    proc = subprocess.CompletedProcess(cmd, proc.returncode, "", stderr)
    if proc.returncode != 0:
        raise ExportError(f"{sources[0]}: gcc failed to build {out.name}:\n{proc.stderr.strip()}")
    warnings = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    if warnings:
        raise ExportError(f"{sources[0]}: gcc warnings while building {out.name} (treated as errors):\n" + "\n".join(warnings))


def build_cs_fmu(plant, work_dir: Path, fmu_path: Path) -> Path:
    """Generate, compile and zip the FMI 2.0 (CS + ME) FMU of `plant` to `fmu_path` (built inside `work_dir`)."""
    identifier = fmu_path.stem
    work = Path(work_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    table = variable_table(plant)
    step, evaluate, fwd = casadi_functions(plant, identifier)
    generated_c = casadi_source(identifier)
    gen = ca.CodeGenerator(generated_c, {"with_header": True, "casadi_real": "double"})
    gen.add(step)
    gen.add(evaluate)
    gen.add(fwd)
    gen.generate(str(work) + "/")
    generated = (work / generated_c).read_text()
    # Deterministic GUID: same model, same code, same variables -> same GUID.
    digest = hashlib.sha256((generated + repr(table)).encode()).hexdigest()
    guid = "{" + str(uuid.UUID(digest[:32])) + "}"
    (work / "fmu_model.h").write_text(model_header(plant, table, guid, identifier))
    shutil.copy(WRAPPER_C, work / WRAPPER_C.name)
    sources = [work / WRAPPER_C.name, work / generated_c]
    binary = work / "binaries" / PLATFORM / f"{identifier}.so"
    _compile(work, sources, binary)
    source_names = [WRAPPER_C.name, generated_c, generated_c[:-2] + ".h", "fmu_model.h"]
    xml = model_description(plant, table, identifier, guid, source_names)
    fmu_path = Path(fmu_path)
    with zipfile.ZipFile(fmu_path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("modelDescription.xml", xml)
        zf.write(binary, f"binaries/{PLATFORM}/{identifier}.so")
        for name in source_names:
            zf.write(work / name, f"sources/{name}")
    normalise_permissions(fmu_path)
    return fmu_path
