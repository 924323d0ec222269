"""FMI 3.0 Model Exchange FMU of a `model.Plant`, via casadi.DaeBuilder.

Input: a Plant (explicit ODE xdot = f(x, u, p) and outputs y = h(x, u, p),
names/units/descriptions/defaults), a work directory and the target path.
Output: `<Model>_me.fmu`, whose modelDescription.xml is repaired to be
standard FMI 3.0:

- CasADi's internal `__assign__<name>__` variables (not legal under the
  'structured' naming convention, and not meant for importers) are removed;
- derivatives get units and descriptions, <UnitDefinitions> lists every unit
  used, and <DefaultExperiment> comes from the model's experiment annotation;
- <ModelStructure> is rewritten from the plant's Jacobian sparsity
  (`structure.py`), with InitialUnknowns exactly as FMI 3.0 requires: outputs
  and state derivatives, never the states themselves (they are initial="exact").

The CasADi-generated FMI wrapper is compiled unchanged except for two checks
in fmi3SetFloat64/GetFloat64: a bounds check on value references (the generated
code indexes its value array without one, so a wrong valueReference from an
importer would read out of bounds), and fmi3Error for a value outside the
variable's declared min/max (the Modelica declarations' min=, max=).
"""
from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

import casadi as ca
import fmpy
from lxml import etree

from .errors import ExportError
from .structure import dependencies
from .units import derivative_unit, unit_definitions

FMPY_HEADERS = Path(fmpy.__file__).resolve().parent / "c-code"


@contextlib.contextmanager
def _cwd(path: Path):
    """DaeBuilder.export_fmu writes into the current directory."""
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def model_identifier(plant, kind: str) -> str:
    """'LWRPitch.LWR4PlusPitch', 'me' -> 'LWR4PlusPitch_me' (also the .fmu file stem)."""
    return f"{plant.name.split('.')[-1]}_{kind}"


def build_dae(plant, identifier: str) -> ca.DaeBuilder:
    """DaeBuilder with the plant's variables; equations by calling plant.ode / plant.output."""
    dae = ca.DaeBuilder(identifier)

    def meta(v):
        d = {"description": v.description}
        if v.unit:
            d["unit"] = v.unit
        return d

    x = [dae.add(v.name, "local", "continuous", dict(start=v.start, initial="exact", **meta(v))) for v in plant.states]
    u = [dae.add(v.name, "input", "continuous", dict(start=0.0, **meta(v))) for v in plant.inputs]
    p = [dae.add(v.name, "parameter", "tunable", dict(start=v.value, **meta(v), **v.declared_range()))
         for v in plant.parameters]
    y = [dae.add(v.name, "output", "continuous", meta(v)) for v in plant.outputs]
    args = (ca.vertcat(*x), ca.vertcat(*u), ca.vertcat(*p))
    dae.eq(dae.der(ca.vertcat(*x)), plant.ode(*args))
    dae.eq(ca.vertcat(*y), plant.output(*args))
    exp = plant.experiment
    dae.set_start_time(exp["StartTime"])
    dae.set_stop_time(exp["StopTime"])
    dae.set_tolerance(exp["Tolerance"])
    dae.set_step_size(exp["Interval"])
    return dae


_VR_GUARD = "    vr = valueReferences[i];\n"
_VR_GUARD_NEW = "    vr = valueReferences[i];\n    if (vr >= N_VAR) return fmi3Error;\n"
_SET_COPY = "    for (j = 0; j < var_sz; ++j) m->v[var_off + j] = values[val_ind++];\n"
_SET_COPY_NEW = ("    for (j = 0; j < var_sz; ++j) {\n"
                 "      if (values[val_ind] < var_min[vr] || values[val_ind] > var_max[vr]) return fmi3Error;\n"
                 "      m->v[var_off + j] = values[val_ind++];\n"
                 "    }\n")
_OFFSETS = "const size_t var_offset[N_VAR + 1]"


def _patch_wrapper(wrapper: Path, model_description: Path) -> None:
    """Two checks CasADi's generated fmi3SetFloat64/GetFloat64 lack: a value reference out of bounds (the value
    array is indexed without one) and a value outside the variable's declared min/max (a negative mass or
    friction, as the FMI 2.0 CS FMU refuses too). The ranges are those of CasADi's modelDescription.xml, i.e.
    of the plant's Modelica declarations, by value reference."""
    text = wrapper.read_text()
    counts = (text.count(_VR_GUARD), text.count(_SET_COPY), text.count(_OFFSETS))
    if counts != (2, 1, 1):  # fmi3SetFloat64 and fmi3GetFloat64; the copy in fmi3SetFloat64; the offset table
        raise ExportError(
            f"{wrapper}: expected 2 value-reference lookups, 1 value copy and 1 offset table in CasADi's FMI "
            f"wrapper, found {counts}; the CasADi version changed, review export/fmi3_me.py"
        )
    bounds = {}
    for el in etree.parse(str(model_description)).getroot().find("ModelVariables"):
        if el.get("valueReference") is not None:
            bounds[int(el.get("valueReference"))] = (el.get("min"), el.get("max"))
    m = re.search(r"#define N_VAR (\d+)", text)
    if not m:
        raise ExportError(f"{wrapper}: no N_VAR in CasADi's FMI wrapper; the CasADi version changed, review export/fmi3_me.py")
    n = int(m.group(1))     # the wrapper's variables; references beyond (CasADi's time) are not in its value array

    def table(name, k, unbounded):
        vals = [bounds.get(vr, (None, None))[k] for vr in range(n)]
        return f"static const double {name}[N_VAR] = {{{', '.join(repr(float(v)) if v else unbounded for v in vals)}}};\n"

    ranges = ("/* declared range by value reference (export/fmi3_me.py) */\n#include <math.h>\n"
              + table("var_min", 0, "-INFINITY") + table("var_max", 1, "INFINITY"))
    text = text.replace(_VR_GUARD, _VR_GUARD_NEW).replace(_SET_COPY, _SET_COPY_NEW)
    text = text.replace(_OFFSETS, ranges + _OFFSETS)
    wrapper.write_text(text)


def repair_model_description(path: Path, plant) -> None:
    """Make CasADi's modelDescription.xml standard FMI 3.0 (see module docstring)."""
    tree = etree.parse(str(path))
    root = tree.getroot()
    root.set("modelName", plant.name)
    root.set("description", f"{plant.name}: elastic-joint plant exported from Modelica via pymoca and CasADi")
    mv = root.find("ModelVariables")
    for el in list(mv):
        if el.get("name", "").startswith("__assign__"):
            mv.remove(el)
    by_name = {el.get("name"): el for el in mv}
    vr = {name: el.get("valueReference") for name, el in by_name.items()}
    missing = [v.name for v in plant.states + plant.inputs + plant.parameters + plant.outputs if v.name not in vr]
    if missing:
        raise ExportError(f"{path}: CasADi did not export the variables {missing}")

    independent = next((el for el in mv if el.get("causality") == "independent"), None)
    if independent is not None:
        independent.set("unit", "s")
        independent.set("description", "simulation time")
    for v in plant.states:
        der = by_name.get(f"der({v.name})")
        if der is None:
            raise ExportError(f"{path}: no derivative variable der({v.name})")
        unit = derivative_unit(v.unit)
        if unit:
            der.set("unit", unit)
        der.set("description", f"time derivative of {v.name}")

    units = [el.get("unit") for el in mv if el.get("unit")]
    old = root.find("UnitDefinitions")
    if old is not None:
        root.remove(old)
    # FMI 3.0 order: ModelExchange, ..., UnitDefinitions, TypeDefinitions,
    # LogCategories, DefaultExperiment, ModelVariables, ModelStructure
    anchor = next(el for el in (root.find("TypeDefinitions"), root.find("LogCategories"),
                                root.find("DefaultExperiment"), mv) if el is not None)
    anchor.addprevious(unit_definitions(units))

    deps = dependencies(plant)
    x_vr = [vr[v.name] for v in plant.states]
    u_vr = [vr[v.name] for v in plant.inputs]
    p_vr = [vr[v.name] for v in plant.parameters]

    def dep_list(xs, us, ps=()):
        return " ".join([x_vr[i] for i in xs] + [u_vr[i] for i in us] + [p_vr[i] for i in ps])

    ms = root.find("ModelStructure")
    for el in list(ms):
        ms.remove(el)
    for i, v in enumerate(plant.outputs):
        etree.SubElement(ms, "Output", valueReference=vr[v.name], dependencies=dep_list(deps.y_x[i], deps.y_u[i]))
    for i, v in enumerate(plant.states):
        etree.SubElement(ms, "ContinuousStateDerivative", valueReference=vr[f"der({v.name})"],
                         dependencies=dep_list(deps.xdot_x[i], deps.xdot_u[i]))
    # Initial unknowns depend on the knowns at initialisation: inputs and the
    # initial="exact" states and parameters.
    for i, v in enumerate(plant.outputs):
        etree.SubElement(ms, "InitialUnknown", valueReference=vr[v.name],
                         dependencies=dep_list(deps.y_x[i], deps.y_u[i], deps.y_p[i]))
    for i, v in enumerate(plant.states):
        etree.SubElement(ms, "InitialUnknown", valueReference=vr[f"der({v.name})"],
                         dependencies=dep_list(deps.xdot_x[i], deps.xdot_u[i], deps.xdot_p[i]))
    etree.indent(tree, space="    ")
    tree.write(str(path), xml_declaration=True, encoding="UTF-8", pretty_print=True)


def build_me_fmu(plant, work_dir: Path, fmu_path: Path) -> Path:
    """Export, compile and pack the FMI 3.0 ME FMU of `plant` to `fmu_path` (built inside `work_dir`)."""
    identifier = fmu_path.stem
    work_dir = Path(work_dir).resolve()
    work_dir.mkdir(parents=True, exist_ok=True)
    dae = build_dae(plant, identifier)
    with _cwd(work_dir):
        try:
            files = dae.export_fmu({"no_warning": True, "with_serialization": False})
            _patch_wrapper(work_dir / f"{identifier}_wrap.c", work_dir / "modelDescription.xml")
            files = dae.compile_fmu(files, {
                "include_dirs": [str(FMPY_HEADERS)],
                "compiler_options": {"flags": ["-O2"], "linker_flags": ["-lm"]},
            })
            repair_model_description(work_dir / "modelDescription.xml", plant)
            packed = dae.pack_fmu(files, {"path": str(Path(fmu_path).resolve())})
        except RuntimeError as exc:
            if isinstance(exc, ExportError):
                raise
            raise ExportError(f"{fmu_path}: CasADi could not export the ME FMU: {exc}") from None
    return Path(packed)
