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

The CasADi-generated FMI wrapper is compiled unchanged except for checks it
lacks (`_patch_wrapper`): a bounds check on value references in
fmi3SetFloat64/GetFloat64 (the generated code indexes its value array without
one, so a wrong valueReference from an importer would read out of bounds);
fmi3Error for a non-finite value or one outside the variable's declared min/max
(the Modelica declarations' min=, max=) in fmi3SetFloat64, logged with the
variable's name through the importer's logger; and fmi3InstantiateModelExchange
refusing an instantiationToken other than its own (CasADi ignores it).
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


# CasADi's generated FMI 3.0 wrapper is patched at these anchors; each must occur as often as given, or the
# CasADi version changed and the patch has to be reviewed (fmi3SetFloat64 and fmi3GetFloat64 share the lookup).
_VR_GUARD = ("    vr = valueReferences[i];\n", 2,
             "    vr = valueReferences[i];\n"
             "    if (vr >= N_VAR) {\n"
             "      fmu_log_error(m, \"no variable with value reference %u\", (unsigned)vr);\n"
             "      return fmi3Error;\n"
             "    }\n")
_SET_COPY = ("    for (j = 0; j < var_sz; ++j) m->v[var_off + j] = values[val_ind++];\n", 1,
             "    for (j = 0; j < var_sz; ++j) {\n"
             "      if (!fmu_settable(m, vr, values[val_ind])) return fmi3Error;\n"
             "      m->v[var_off + j] = values[val_ind++];\n"
             "    }\n")
_MEMORY_FIELDS = ("  const char* instance_name;\n", 1,
                  "  const char* instance_name;\n"
                  "  // the importer's logger (export/fmi3_me.py: CasADi's wrapper logs nothing)\n"
                  "  fmi3LogMessageCallback log_message;\n"
                  "  fmi3InstanceEnvironment log_env;\n")
_MEMORY_END = ("} casadi_fmi_memory;\n", 1, None)  # replaced by _HELPERS, which need the complete type
_KEEP_LOGGER = ("    m->instance_name = instanceName;\n", 1,
                "    m->instance_name = instanceName;\n"
                "    m->log_message = logMessage;\n"
                "    m->log_env = instanceEnvironment;\n")
_TOKEN_CHECK = ("  // Allocate memory structure\n", 1,
                "  // A modelDescription.xml of another build: its variables need not be this binary's\n"
                "  if (!instantiationToken || strcmp(instantiationToken, FMU_INSTANTIATION_TOKEN) != 0) {\n"
                "    if (logMessage) logMessage(instanceEnvironment, fmi3Error, \"logStatusError\", FMU_TOKEN_MISMATCH);\n"
                "    return NULL;\n"
                "  }\n"
                "  // Allocate memory structure\n")
_OFFSETS = ("const size_t var_offset[N_VAR + 1]", 1, None)  # the tables go before it

_HELPERS = r"""} casadi_fmi_memory;
/* export/fmi3_me.py: errors are logged through the importer's logger, naming the variable */
static void fmu_log_error(casadi_fmi_memory* m, const char* fmt, ...) {
  char buf[512];
  va_list ap;
  if (!m || !m->log_message) return;
  va_start(ap, fmt);
  vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  m->log_message(m->log_env, fmi3Error, "logStatusError", buf);
}
/* a value fmi3SetFloat64 may store: finite (NaN passes every comparison, so the range check alone
   lets it through) and within the variable's declared min/max */
static int fmu_settable(casadi_fmi_memory* m, fmi3ValueReference vr, double value) {
  if (!isfinite(value)) {
    fmu_log_error(m, "fmi3SetFloat64: '%s' = %g is not a finite number", var_name[vr], value);
    return 0;
  }
  if (value < var_min[vr] || value > var_max[vr]) {
    fmu_log_error(m, "fmi3SetFloat64: '%s' = %g is outside its declared range [%g, %g]", var_name[vr], value,
                  var_min[vr], var_max[vr]);
    return 0;
  }
  return 1;
}
"""


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _patch_wrapper(wrapper: Path, model_description: Path, model_name: str) -> None:
    """Checks CasADi's generated wrapper lacks, so that the ME FMU refuses what the FMI 2.0 CS FMU refuses:
    - fmi3SetFloat64/GetFloat64: a value reference out of bounds (the value array is indexed without a check);
    - fmi3SetFloat64: a non-finite value, or one outside the variable's declared min/max (a negative mass or
      friction), with fmi3Error and a log message naming the variable (ranges and names from CasADi's
      modelDescription.xml, i.e. the plant's Modelica declarations, by value reference);
    - fmi3InstantiateModelExchange: an instantiationToken other than the one this binary was built with."""
    text = wrapper.read_text()
    anchors = (_VR_GUARD, _SET_COPY, _MEMORY_FIELDS, _MEMORY_END, _KEEP_LOGGER, _TOKEN_CHECK, _OFFSETS)
    found = [text.count(a) for a, _, _ in anchors]
    m = re.search(r"#define N_VAR (\d+)", text)
    if found != [n for _, n, _ in anchors] or not m:
        raise ExportError(
            f"{wrapper}: CasADi's FMI wrapper does not have the code export/fmi3_me.py patches (anchors found "
            f"{found} times, expected {[n for _, n, _ in anchors]}; N_VAR {'found' if m else 'missing'}); "
            "the CasADi version changed, review export/fmi3_me.py"
        )
    root = etree.parse(str(model_description)).getroot()
    token = root.get("instantiationToken")
    if not token:
        raise ExportError(f"{model_description}: CasADi wrote no instantiationToken")
    declared = {}
    for el in root.find("ModelVariables"):
        if el.get("valueReference") is not None:
            declared[int(el.get("valueReference"))] = el
    n = int(m.group(1))     # the wrapper's variables; references beyond (CasADi's time) are not in its value array

    def table(ctype, name, cell):
        return f"static const {ctype} {name}[N_VAR] = {{{', '.join(cell(declared.get(vr)) for vr in range(n))}}};\n"

    def bound(key, unbounded):
        return lambda el: repr(float(el.get(key))) if el is not None and el.get(key) else unbounded

    tables = ("/* export/fmi3_me.py: declared range and name by value reference, the binary's instantiationToken */\n"
              "#include <math.h>\n#include <stdarg.h>\n#include <stdio.h>\n#include <string.h>\n"
              f"#define FMU_INSTANTIATION_TOKEN {_c_string(token)}\n"
              f"#define FMU_TOKEN_MISMATCH {_c_string(model_name + ': instantiationToken does not match this binary')}\n"
              + table("double", "var_min", bound("min", "-INFINITY")) + table("double", "var_max", bound("max", "INFINITY"))
              + table("char* const", "var_name", lambda el: _c_string(el.get("name")) if el is not None else '"?"'))
    for anchor, _, replacement in (_VR_GUARD, _SET_COPY, _MEMORY_FIELDS, _KEEP_LOGGER, _TOKEN_CHECK):
        text = text.replace(anchor, replacement)
    text = text.replace(_MEMORY_END[0], _HELPERS)
    text = text.replace(_OFFSETS[0], tables + _OFFSETS[0])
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
    if root.find("LogCategories") is None:  # the category the patched wrapper logs its errors under
        cats = etree.Element("LogCategories")
        etree.SubElement(cats, "Category", name="logStatusError",
                         description="errors: a value refused by fmi3SetFloat64, an instantiationToken of another build")
        next(el for el in (root.find("DefaultExperiment"), mv) if el is not None).addprevious(cats)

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
            _patch_wrapper(work_dir / f"{identifier}_wrap.c", work_dir / "modelDescription.xml", plant.name)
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
