"""FMI 3.0 Model Exchange FMU of a `model.Plant`, via casadi.DaeBuilder.

Input: a Plant (explicit ODE xdot = f(x, u, p) and outputs y = h(x, u, p),
names/units/descriptions/defaults), a work directory and the target path.
Output: `<Model>_me.fmu`, whose modelDescription.xml is repaired to be
standard FMI 3.0:

- CasADi's internal `__assign__<name>__` variables (not legal under the
  'structured' naming convention, and not meant for importers) are removed;
- start values are written to full precision (CasADi's have 6 significant digits);
- derivatives get units and descriptions, <UnitDefinitions> lists every unit
  used, and <DefaultExperiment> comes from the model's experiment annotation;
- <ModelStructure> is rewritten from the plant's Jacobian sparsity
  (`structure.py`), with InitialUnknowns exactly as FMI 3.0 requires: outputs
  and state derivatives, never the states themselves (they are initial="exact");
- <Annotations> holds the plant record (export/plant_record.py: what the FMU was exported from).

The CasADi-generated FMI wrapper is compiled unchanged except for checks it
lacks (`_patch_wrapper`): a bounds check on value references in
fmi3SetFloat64/GetFloat64 (the generated code indexes its value array without
one, so a wrong valueReference from an importer would read out of bounds);
fmi3Error for a non-finite value or one outside the variable's declared min/max
(the Modelica declarations' min=, max=) in fmi3SetFloat64, logged with the
variable's name through the importer's logger; fmi3InstantiateModelExchange
refusing an instantiationToken other than its own (CasADi ignores it); and
around its functions (`_GUARDS`) what a generic importer relies on and CasADi
does not check: the FMI 3.0 state machine (each call in the states the
standard allows, FMI 3.0.2's: a state settable by fmi3SetFloat64 until
termination, a tunable parameter outside Continuous-Time Mode), value references that
modelDescription.xml declares (an output or a derivative cannot be set), the
array lengths the importer passes (state vectors, values, seeds and
sensitivities of the directional and adjoint derivatives), both flags of
fmi3CompletedIntegratorStep set, and fmi3GetEventIndicators without event
indicators returning fmi3OK (CasADi: fmi3Fatal, which stops fmpy's Euler).
What CasADi does not implement answers fmi3Error with a log message instead of
fmi3Fatal, and a getter or setter of a type the FMU has no variable of answers
fmi3OK for no value references (`_NOT_PROVIDED`).
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import re
import uuid
from pathlib import Path

import casadi as ca
import fmpy
from lxml import etree

from atomicdir import raise_pending_interrupt
from model.units import derivative_unit

from .archive import normalise_permissions
from .errors import ExportError
from .plant_record import record_annotation
from .structure import dependencies
from .units import unit_definitions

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
                  "  fmi3InstanceEnvironment log_env;\n"
                  "  // the FMI 3.0 state the instance is in (export/fmi3_me.py: CasADi's wrapper keeps none)\n"
                  "  int mode;\n"
                  "  // a parameter set since the last finite evaluation: a value not finite then is a singular model\n"
                  "  // (fmi3Error), not states outside the model's domain (fmi3Discard); export/fmi3_me.py\n"
                  "  int parameter_set;\n"
                  "  // inside fmi3GetContinuousStateDerivatives, whose own check names it (CasADi reads by GetFloat64)\n"
                  "  int in_derivatives;\n")
_MEMORY_END = ("} casadi_fmi_memory;\n", 1, None)  # replaced by _HELPERS, which need the complete type
_KEEP_LOGGER = ("    m->instance_name = instanceName;\n", 1,
                "    m->instance_name = instanceName;\n"
                "    m->log_message = logMessage;\n"
                "    m->log_env = instanceEnvironment;\n"
                "    m->parameter_set = 0;\n"
                "    m->in_derivatives = 0;\n")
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
static void fmu_vlog(casadi_fmi_memory* m, fmi3Status status, const char* fmt, va_list ap) {
  char buf[512];
  if (!m || !m->log_message) return;
  vsnprintf(buf, sizeof buf, fmt, ap);
  m->log_message(m->log_env, status, status == fmi3Discard ? "logStatusDiscard" : "logStatusError", buf);
}
static void fmu_log_error(casadi_fmi_memory* m, const char* fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  fmu_vlog(m, fmi3Error, fmt, ap);
  va_end(ap);
}
/* a message of another status than fmi3Error (fmi3Discard: a value outside the model's domain) */
static void fmu_log(casadi_fmi_memory* m, fmi3Status status, const char* fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  fmu_vlog(m, status, fmt, ap);
  va_end(ap);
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


# CasADi's definitions of these functions are renamed to static casadi_<name> and called from _GUARDS, which check
# what CasADi's wrapper does not: the FMI 3.0 state machine, the value references (declared, settable in the
# current state) and the array lengths an importer passes.
_GUARDED = ("fmi3Reset", "fmi3EnterInitializationMode", "fmi3ExitInitializationMode", "fmi3EnterEventMode",
            "fmi3EnterContinuousTimeMode", "fmi3UpdateDiscreteStates", "fmi3Terminate", "fmi3SetTime",
            "fmi3SetFloat64", "fmi3GetFloat64", "fmi3SetContinuousStates", "fmi3GetContinuousStates",
            "fmi3GetContinuousStateDerivatives", "fmi3GetNominalsOfContinuousStates", "fmi3GetEventIndicators",
            "fmi3CompletedIntegratorStep", "fmi3GetDirectionalDerivative", "fmi3GetAdjointDerivative")
_END = ('#ifdef __cplusplus\n} /* extern "C" */', 1, None)  # _GUARDS go before it

_GUARDS = r"""
/* ---- export/fmi3_me.py: the FMI 3.0 state machine and argument checks around CasADi's functions ---- */
#define FMU_INSTANTIATED 1
#define FMU_INITIALIZATION 2
#define FMU_EVENT 4
#define FMU_CONTINUOUS_TIME 8
#define FMU_TERMINATED 16
/* the states in which each call is allowed (as the FMI 3.0 Reference FMUs allow them) */
#define FMU_EVALUATED (FMU_INITIALIZATION | FMU_EVENT | FMU_CONTINUOUS_TIME | FMU_TERMINATED)
static const char* fmu_mode_name(int mode) {
  switch (mode) {
    case FMU_INSTANTIATED: return "Instantiated";
    case FMU_INITIALIZATION: return "Initialization Mode";
    case FMU_EVENT: return "Event Mode";
    case FMU_CONTINUOUS_TIME: return "Continuous-Time Mode";
    default: return "Terminated";
  }
}
/* a derivative or output that is not finite: where states an integrator's trial step put outside the model's domain
   (after the initialisation, the parameters unchanged since the last finite evaluation), fmi3Discard, as FMI 3.0
   has it for a function outside its domain, so that the integrator may retry with a smaller step; else (in
   Initialization Mode, or after a parameter was set) a singular model, fmi3Error. Its NaN had been returned with
   fmi3OK, to surface later as the importer's integrator failing */
static fmi3Status fmu_not_finite(casadi_fmi_memory* m, const char* fn, const char* name, double value) {
  if ((m->mode & (FMU_EVENT | FMU_CONTINUOUS_TIME)) && !m->parameter_set) {
    fmu_log(m, fmi3Discard, "%s: '%s' is %g at these states: outside the model's domain (a smaller step may "
            "recover)", fn, name, value);
    return fmi3Discard;
  }
  fmu_log_error(m, "%s: '%s' is %g: the model is singular there (a parameter at the end of its declared range, e.g. "
                "an inertia or mass of 0)", fn, name, value);
  return fmi3Error;
}
static int fmu_allowed(casadi_fmi_memory* m, int modes, const char* fn) {
  if (!m) return 0;
  if (m->mode & modes) return 1;
  fmu_log_error(m, "%s: not allowed in %s (FMI 3.0 state machine)", fn, fmu_mode_name(m->mode));
  return 0;
}
/* every value reference declared in modelDescription.xml; the number of values they take (all scalars here) */
static int fmu_declared(casadi_fmi_memory* m, const char* fn, const fmi3ValueReference vrs[], size_t n, size_t* nvalues) {
  size_t i;
  *nvalues = 0;
  if (n > 0 && !vrs) return 0;
  for (i = 0; i < n; ++i) {
    if (vrs[i] >= N_VAR || var_kind[vrs[i]] == FMU_UNDECLARED) {
      fmu_log_error(m, "%s: no variable with value reference %u", fn, (unsigned)vrs[i]);
      return 0;
    }
    *nvalues += var_offset[vrs[i] + 1] - var_offset[vrs[i]];
  }
  return 1;
}
static int fmu_count(casadi_fmi_memory* m, const char* fn, const char* what, size_t given, size_t expected) {
  if (given == expected) return 1;
  fmu_log_error(m, "%s: %s is %u, expected %u", fn, what, (unsigned)given, (unsigned)expected);
  return 0;
}
/* who may set what when: states until termination (FMI 3.0.2: in Continuous-Time Mode, and in Event Mode where
   reinit = false, as here; 3.0.1 had them set only by fmi3SetContinuousStates there), tunable parameters outside
   Continuous-Time Mode, inputs until termination; calculated variables never */
static int fmu_may_set(casadi_fmi_memory* m, fmi3ValueReference vr) {
  int modes;
  switch (var_kind[vr]) {
    case FMU_STATE: modes = FMU_INSTANTIATED | FMU_INITIALIZATION | FMU_EVENT | FMU_CONTINUOUS_TIME; break;
    case FMU_PARAMETER: modes = FMU_INSTANTIATED | FMU_INITIALIZATION | FMU_EVENT; break;
    case FMU_INPUT: modes = FMU_INSTANTIATED | FMU_INITIALIZATION | FMU_EVENT | FMU_CONTINUOUS_TIME; break;
    default:
      fmu_log_error(m, "fmi3SetFloat64: '%s' is calculated and cannot be set", var_name[vr]);
      return 0;
  }
  if (m->mode & modes) return 1;
  fmu_log_error(m, "fmi3SetFloat64: '%s' cannot be set in %s", var_name[vr], fmu_mode_name(m->mode));
  return 0;
}
FMI3_Export fmi3Status fmi3Reset(fmi3Instance instance) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!m) return fmi3Error;
  m->mode = FMU_INSTANTIATED;
  return casadi_fmi3Reset(instance);
}
FMI3_Export fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
    fmi3Float64 tolerance, fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_INSTANTIATED, "fmi3EnterInitializationMode")) return fmi3Error;
  if (!isfinite(startTime)) {
    fmu_log_error(m, "fmi3EnterInitializationMode: startTime %g is not a finite number", startTime);
    return fmi3Error;
  }
  m->mode = FMU_INITIALIZATION;
  return casadi_fmi3EnterInitializationMode(instance, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime);
}
FMI3_Export fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  fmi3Float64 xdot[N_X];
  size_t i;
  fmi3Status status;
  if (!fmu_allowed(m, FMU_INITIALIZATION, "fmi3ExitInitializationMode")) return fmi3Error;
  /* a parameter within its declared range can make the model singular (a motor inertia of 0): refused here, where
     the importer can still change it, as the FMI 2.0 FMU does (the instance stays in Initialization Mode) */
  m->in_derivatives = 1;
  status = casadi_fmi3GetContinuousStateDerivatives(instance, xdot, N_X);
  m->in_derivatives = 0;
  for (i = 0; status == fmi3OK && i < N_X; ++i)
    if (!isfinite(xdot[i])) {
      fmu_log_error(m, "fmi3ExitInitializationMode: the derivative of '%s' is %g at the start: the model is "
                    "singular there (a parameter at the end of its declared range, e.g. an inertia or mass of 0)",
                    var_name[x_vr[i]], xdot[i]);
      return fmi3Error;
    }
  if (status != fmi3OK) return status;
  m->mode = FMU_EVENT;
  m->parameter_set = 0;
  return casadi_fmi3ExitInitializationMode(instance);
}
FMI3_Export fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_CONTINUOUS_TIME, "fmi3EnterEventMode")) return fmi3Error;
  m->mode = FMU_EVENT;
  return casadi_fmi3EnterEventMode(instance);
}
FMI3_Export fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVENT, "fmi3EnterContinuousTimeMode")) return fmi3Error;
  m->mode = FMU_CONTINUOUS_TIME;
  return casadi_fmi3EnterContinuousTimeMode(instance);
}
FMI3_Export fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean* discreteStatesNeedUpdate,
    fmi3Boolean* terminateSimulation, fmi3Boolean* nominalsOfContinuousStatesChanged,
    fmi3Boolean* valuesOfContinuousStatesChanged, fmi3Boolean* nextEventTimeDefined, fmi3Float64* nextEventTime) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVENT, "fmi3UpdateDiscreteStates")) return fmi3Error;
  if (!discreteStatesNeedUpdate || !terminateSimulation || !nominalsOfContinuousStatesChanged
      || !valuesOfContinuousStatesChanged || !nextEventTimeDefined || !nextEventTime) return fmi3Error;
  *nextEventTime = 0.0;  /* CasADi leaves it unset; defined or not, an importer may read it */
  return casadi_fmi3UpdateDiscreteStates(instance, discreteStatesNeedUpdate, terminateSimulation,
      nominalsOfContinuousStatesChanged, valuesOfContinuousStatesChanged, nextEventTimeDefined, nextEventTime);
}
FMI3_Export fmi3Status fmi3Terminate(fmi3Instance instance) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVENT | FMU_CONTINUOUS_TIME, "fmi3Terminate")) return fmi3Error;
  m->mode = FMU_TERMINATED;
  return casadi_fmi3Terminate(instance);
}
FMI3_Export fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
  if (!fmu_allowed((casadi_fmi_memory*)instance, FMU_EVENT | FMU_CONTINUOUS_TIME, "fmi3SetTime")) return fmi3Error;
  if (!isfinite(time)) {
    fmu_log_error((casadi_fmi_memory*)instance, "fmi3SetTime: time %g is not a finite number", time);
    return fmi3Error;
  }
  return casadi_fmi3SetTime(instance, time);
}
FMI3_Export fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
    size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  size_t i, k, n;
  if (!m || !fmu_declared(m, "fmi3SetFloat64", valueReferences, nValueReferences, &n)) return fmi3Error;
  if (!fmu_count(m, "fmi3SetFloat64", "nValues", nValues, n) || (n > 0 && !values)) return fmi3Error;
  /* the value first (its message names what is wrong with it), then whether it may be set now */
  for (i = 0, k = 0; i < nValueReferences; k += var_offset[valueReferences[i] + 1] - var_offset[valueReferences[i]], ++i)
    if (!fmu_settable(m, valueReferences[i], values[k]) || !fmu_may_set(m, valueReferences[i])) return fmi3Error;
  for (i = 0; i < nValueReferences; ++i)
    if (var_kind[valueReferences[i]] == FMU_PARAMETER) m->parameter_set = 1;
  return casadi_fmi3SetFloat64(instance, valueReferences, nValueReferences, values, nValues);
}
FMI3_Export fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
    size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  size_t n, i;
  fmi3Status status;
  if (!m) return fmi3Error;
  /* the independent variable time can always be read (FMI 3.0 section 2.4.7.4: set by startTime, fmi3SetTime);
     CasADi's wrapper does not answer its value reference. One value reference at a time where it is asked for */
  for (i = 0; i < nValueReferences && valueReferences && valueReferences[i] != FMU_TIME_VR; ++i) {}
  if (i < nValueReferences) {
    if (!fmu_count(m, "fmi3GetFloat64", "nValues", nValues, nValueReferences) || !values) return fmi3Error;
    if (m->mode == FMU_INSTANTIATED) {
      fmu_log_error(m, "fmi3GetFloat64: time is not set before fmi3EnterInitializationMode (its startTime)");
      return fmi3Error;
    }
    for (i = 0; i < nValueReferences; ++i) {
      if (valueReferences[i] == FMU_TIME_VR) {
        values[i] = m->t;
        continue;
      }
      status = fmi3GetFloat64(instance, &valueReferences[i], 1, &values[i], 1);
      if (status != fmi3OK) return status;
    }
    return fmi3OK;
  }
  if (!fmu_declared(m, "fmi3GetFloat64", valueReferences, nValueReferences, &n)) return fmi3Error;
  if (!fmu_count(m, "fmi3GetFloat64", "nValues", nValues, n) || (n > 0 && !values)) return fmi3Error;
  status = casadi_fmi3GetFloat64(instance, valueReferences, nValueReferences, values, nValues);
  if (m->in_derivatives || status != fmi3OK) return status;
  /* a calculated value (derivative, output) that is not finite: fmu_not_finite's status */
  for (i = 0, n = 0; i < nValueReferences; n += var_offset[valueReferences[i] + 1] - var_offset[valueReferences[i]], ++i)
    if (var_kind[valueReferences[i]] == FMU_CALCULATED && !isfinite(values[n]))
      return fmu_not_finite(m, "fmi3GetFloat64", var_name[valueReferences[i]], values[n]);
  if (nValueReferences > 0) m->parameter_set = 0;
  return status;
}
/* CasADi's state vector functions copy N_X values whatever length the importer passes */
FMI3_Export fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
    size_t nContinuousStates) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  size_t i;
  if (!fmu_allowed(m, FMU_CONTINUOUS_TIME, "fmi3SetContinuousStates")) return fmi3Error;
  if (!fmu_count(m, "fmi3SetContinuousStates", "nContinuousStates", nContinuousStates, N_X)) return fmi3Error;
  for (i = 0; i < N_X; ++i) if (!fmu_settable(m, x_vr[i], continuousStates[i])) return fmi3Error;
  /* not CasADi's: its own checks none of these */
  (void)casadi_fmi3SetContinuousStates;
  return casadi_fmi3SetFloat64(instance, x_vr, N_X, continuousStates, N_X);
}
FMI3_Export fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
    size_t nContinuousStates) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVALUATED, "fmi3GetContinuousStates")) return fmi3Error;
  if (!fmu_count(m, "fmi3GetContinuousStates", "nContinuousStates", nContinuousStates, N_X)) return fmi3Error;
  return casadi_fmi3GetContinuousStates(instance, continuousStates, N_X);
}
FMI3_Export fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
    size_t nContinuousStates) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  fmi3Status status;
  size_t i;
  if (!fmu_allowed(m, FMU_EVALUATED, "fmi3GetContinuousStateDerivatives")) return fmi3Error;
  if (!fmu_count(m, "fmi3GetContinuousStateDerivatives", "nContinuousStates", nContinuousStates, N_X)) return fmi3Error;
  m->in_derivatives = 1;       /* CasADi reads them by fmi3GetFloat64: checked here, under this name */
  status = casadi_fmi3GetContinuousStateDerivatives(instance, derivatives, N_X);
  m->in_derivatives = 0;
  for (i = 0; status == fmi3OK && i < N_X; ++i)
    if (!isfinite(derivatives[i]))
      return fmu_not_finite(m, "fmi3GetContinuousStateDerivatives", var_name[x_vr[i] + 0], derivatives[i]);
  if (status == fmi3OK) m->parameter_set = 0;
  return status;
}
FMI3_Export fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
    size_t nContinuousStates) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVALUATED, "fmi3GetNominalsOfContinuousStates")) return fmi3Error;
  if (!fmu_count(m, "fmi3GetNominalsOfContinuousStates", "nContinuousStates", nContinuousStates, N_X)) return fmi3Error;
  return casadi_fmi3GetNominalsOfContinuousStates(instance, nominals, nContinuousStates);
}
/* CasADi returns fmi3Fatal for a model without event indicators, which fails fmpy's Euler and any importer
   that asks for the (zero) indicators */
FMI3_Export fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
    size_t nEventIndicators) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_EVALUATED, "fmi3GetEventIndicators")) return fmi3Error;
  if (!fmu_count(m, "fmi3GetEventIndicators", "nEventIndicators", nEventIndicators, N_ZERO)) return fmi3Error;
#if N_ZERO > 0
  return casadi_fmi3GetEventIndicators(instance, eventIndicators, nEventIndicators);
#else
  (void)casadi_fmi3GetEventIndicators;
  (void)eventIndicators;
  return fmi3OK;
#endif
}
/* CasADi leaves both flags unset: an importer's uninitialised variables decided whether to stop */
FMI3_Export fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
    fmi3Boolean* enterEventMode, fmi3Boolean* terminateSimulation) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)instance;
  if (!fmu_allowed(m, FMU_CONTINUOUS_TIME, "fmi3CompletedIntegratorStep")) return fmi3Error;
  if (!enterEventMode || !terminateSimulation) return fmi3Error;
  *enterEventMode = fmi3False;
  *terminateSimulation = fmi3False;
  return casadi_fmi3CompletedIntegratorStep(instance, noSetFMUStatePriorToCurrentPoint, enterEventMode, terminateSimulation);
}
/* CasADi indexes its arrays by these value references and lengths unchecked */
static int fmu_derivative_call(casadi_fmi_memory* m, const char* fn, const fmi3ValueReference unknowns[],
    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, size_t nSeed, size_t nSensitivity,
    int adjoint) {
  size_t nu, nk, i;
  if (!fmu_allowed(m, FMU_EVALUATED, fn)) return 0;
  if (!fmu_declared(m, fn, unknowns, nUnknowns, &nu) || !fmu_declared(m, fn, knowns, nKnowns, &nk)) return 0;
  if (!fmu_count(m, fn, "nSeed", nSeed, adjoint ? nu : nk) || !fmu_count(m, fn, "nSensitivity", nSensitivity, adjoint ? nk : nu))
    return 0;
  /* CasADi's evaluation writes the sensitivities of every variable into m->d and clears only those asked for; the
     next call read the rest as seeds (a directional derivative after an adjoint one was off by thousands) */
  for (i = 0; i < SZ_MEM; ++i) m->d[i] = 0;
  return 1;
}
FMI3_Export fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
    fmi3Float64 sensitivity[], size_t nSensitivity) {
  if (!fmu_derivative_call((casadi_fmi_memory*)instance, "fmi3GetDirectionalDerivative", unknowns, nUnknowns,
                           knowns, nKnowns, nSeed, nSensitivity, 0)) return fmi3Error;
  return casadi_fmi3GetDirectionalDerivative(instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed,
                                             sensitivity, nSensitivity);
}
FMI3_Export fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
    fmi3Float64 sensitivity[], size_t nSensitivity) {
  if (!fmu_derivative_call((casadi_fmi_memory*)instance, "fmi3GetAdjointDerivative", unknowns, nUnknowns,
                           knowns, nKnowns, nSeed, nSensitivity, 1)) return fmi3Error;
  return casadi_fmi3GetAdjointDerivative(instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed,
                                         sensitivity, nSensitivity);
}
"""


# CasADi's functions without an implementation answer fmi3Fatal ("every instance is corrupted"), also a getter or
# setter of a type the FMU has no variable of called with no value references, which is a valid call (the CS
# FMU answers fmi2OK): those answer fmi3OK for no value reference, the others fmi3Error with a log message.
_NOT_PROVIDED = re.compile(r"^FMI3_Export fmi3Status (fmi3\w+)\(([^)]*)\) \{\n(?:[ \t]*//[^\n]*\n)*[ \t]*return fmi3Fatal;\n[ \t]*\}",
                           re.M)
_OTHER_TYPES = ("Float32", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64", "Boolean",
                "String", "Binary", "Clock")


def _not_provided(match: re.Match) -> str:
    name, params = match.group(1), match.group(2)
    body = f"  fmu_log_error((casadi_fmi_memory*)instance, \"{name}: not provided by this FMU\");\n  return fmi3Error;\n"
    if re.fullmatch(rf"fmi3(?:Get|Set)(?:{'|'.join(_OTHER_TYPES)})", name):
        body = ("  /* export/fmi3_me.py: the FMU has no variable of this type */\n"
                "  if (nValueReferences == 0) return fmi3OK;\n"
                f"  fmu_log_error((casadi_fmi_memory*)instance, \"{name}: the FMU has no variable of this type\");\n"
                "  return fmi3Error;\n")
    return f"FMI3_Export fmi3Status {name}({params}) {{\n{body}}}"


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _internal(name: str) -> bool:
    """CasADi's own `__assign__<name>__` variables: not declared in the FMU's modelDescription.xml."""
    return name.startswith("__assign__")


def _variable_kind(el) -> str:
    """What fmi3SetFloat64 may do with the variable of CasADi's modelDescription element `el` (None: no variable)."""
    if el is None or _internal(el.get("name", "")):
        return "FMU_UNDECLARED"
    causality = el.get("causality", "local")
    if causality in ("parameter", "input"):
        return f"FMU_{causality.upper()}"
    return "FMU_STATE" if causality == "local" and el.get("initial") == "exact" else "FMU_CALCULATED"


# CasADi's wrapper defines its tables and evaluation functions with external linkage under the same names in every
# FMU (evaluate, start, x_vr, var_offset, ...): two FMUs built from their sources into one program (the static
# linking that FMI3_FUNCTION_PREFIX is for) collided at the link. The shipped binary hides them
# (-fvisibility=hidden); made static, they are each FMU's own in any build.
_FILE_LOCAL = re.compile(r"^(const size_t var_offset\[|casadi_real start\[|fmi3ValueReference \w+_vr\[|"
                         r"int evaluate\w*\(casadi_fmi_memory\* m\) \{)", re.M)
_FILE_LOCAL_COUNT = 14      # var_offset, start, 8 value-reference tables, evaluate{,_forward,_adjoint,_transition}


def _iso_c_arrays(text: str) -> str:
    """CasADi sizes its tables and buffers by macros that are 0 for a model without algebraic variables or events
    (N_Z, N_ZERO, SZ_IW), and initialises the empty tables with {}: zero-size arrays and empty braces are not ISO C,
    and MSVC refuses them (the only way to the ME FMU on Windows is a build of its sources/). Each such array gets
    one unused element, its table the initialiser {0}; the code indexes them below their macro, so never that one."""
    zero = re.findall(r"^#define (\w+) 0$", text, re.M)
    for macro in zero:
        text = re.sub(rf"(\w\[){macro}\] = \{{\}};", rf"\g<1>{macro} + 1] = {{0}};  /* + 1: ISO C has no zero-size "
                      "array */", text)
        text = re.sub(rf"^(\s+[\w ]+ \w+\[){macro}\];", rf"\g<1>{macro} + 1];  /* + 1: ISO C has no zero-size array */",
                      text, flags=re.M)
    return text


def _patch_wrapper(wrapper: Path, model_description: Path, model_name: str) -> int:
    """Checks CasADi's generated wrapper lacks, so that the ME FMU refuses what the FMI 2.0 CS FMU refuses:
    - fmi3SetFloat64/GetFloat64: a value reference out of bounds (the value array is indexed without a check);
    - fmi3SetFloat64: a non-finite value, or one outside the variable's declared min/max (a negative mass or
      friction), with fmi3Error and a log message naming the variable (ranges and names from CasADi's
      modelDescription.xml, i.e. the plant's Modelica declarations, by value reference);
    - fmi3InstantiateModelExchange: an instantiationToken other than the one this binary was built with;
    - the functions of _GUARDED: CasADi's definitions become static casadi_<name>, called by _GUARDS after their
      checks (state machine, declared value references by kind, lengths);
    - CasADi's tables and evaluation functions become static (_FILE_LOCAL);
    - fmi3GetFloat64 answers the independent variable time, under the value reference returned (CasADi declares it
      with 4294967295 and refuses to read it);
    - the zero-size arrays and empty initialisers of a model without algebraic variables or events are made ISO C
      (`_iso_c_arrays`)."""
    text = wrapper.read_text()
    anchors = (_VR_GUARD, _SET_COPY, _MEMORY_FIELDS, _MEMORY_END, _KEEP_LOGGER, _TOKEN_CHECK, _OFFSETS, _END)
    found = [text.count(a) for a, _, _ in anchors]
    definitions = {name: re.compile(rf"^(?:FMI3_Export )?fmi3Status {name}\(", re.M) for name in _GUARDED}
    found += [len(d.findall(text)) for d in definitions.values()] + [len(_FILE_LOCAL.findall(text))]
    expected = [n for _, n, _ in anchors] + [1] * len(definitions) + [_FILE_LOCAL_COUNT]
    not_provided = {mt.group(1) for mt in _NOT_PROVIDED.finditer(text)}
    accessors = {f"fmi3{op}{t}" for op in ("Get", "Set") for t in _OTHER_TYPES}
    found.append(len(accessors & not_provided))
    expected.append(len(accessors))
    m = re.search(r"#define N_VAR (\d+)", text)
    if found != expected or not m:
        raise ExportError(
            f"{wrapper}: CasADi's FMI wrapper does not have the code export/fmi3_me.py patches (anchors found "
            f"{found} times, expected {expected}; N_VAR {'found' if m else 'missing'}); "
            "the CasADi version changed, review export/fmi3_me.py"
        )
    tree = etree.parse(str(model_description))
    root = tree.getroot()
    if not root.get("instantiationToken"):
        raise ExportError(f"{model_description}: CasADi wrote no instantiationToken")
    # CasADi's token is random per build: the same model, the same code gets the same token here (as the CS FMU's
    # guid), so that an importer caching FMUs by token sees a rebuild of identical sources as the same FMU
    generated = wrapper.with_name(wrapper.name.replace("_wrap.c", ".c"))
    digest = hashlib.sha256((text + (generated.read_text() if generated.is_file() else "")).encode()).hexdigest()
    token = "{" + str(uuid.UUID(digest[:32])) + "}"
    root.set("instantiationToken", token)
    tree.write(str(model_description), xml_declaration=True, encoding="UTF-8")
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
              f"#define FMU_TIME_VR {n}u\n"
              f"#define FMU_TOKEN_MISMATCH {_c_string(model_name + ': instantiationToken does not match this binary')}\n"
              + table("double", "var_min", bound("min", "-INFINITY")) + table("double", "var_max", bound("max", "INFINITY"))
              + table("char* const", "var_name", lambda el: _c_string(el.get("name")) if el is not None else '"?"')
              + "enum { FMU_UNDECLARED, FMU_STATE, FMU_INPUT, FMU_PARAMETER, FMU_CALCULATED };\n"
              + table("unsigned char", "var_kind", _variable_kind))
    for anchor, _, replacement in (_VR_GUARD, _SET_COPY, _MEMORY_FIELDS, _KEEP_LOGGER, _TOKEN_CHECK):
        text = text.replace(anchor, replacement)
    text = text.replace(_MEMORY_END[0], _HELPERS)
    text = text.replace(_OFFSETS[0], tables + _OFFSETS[0])
    text = _FILE_LOCAL.sub(r"static \1", text)
    for name, definition in definitions.items():
        text = definition.sub(f"static fmi3Status casadi_{name}(", text)
    text = text.replace(_END[0], _GUARDS + _END[0])
    text = _NOT_PROVIDED.sub(_not_provided, text)
    text = _iso_c_arrays(text)
    wrapper.write_text(text)
    return n       # the value reference of the independent variable time (FMU_TIME_VR): the first past the table


def repair_model_description(path: Path, plant, time_vr: int | None = None) -> None:
    """Make CasADi's modelDescription.xml standard FMI 3.0 (see module docstring)."""
    tree = etree.parse(str(path))
    root = tree.getroot()
    root.set("modelName", plant.name)
    root.set("description", f"{plant.name}: elastic-joint plant exported from Modelica via pymoca and CasADi")
    mv = root.find("ModelVariables")
    for el in list(mv):
        if _internal(el.get("name", "")):
            mv.remove(el)
    by_name = {el.get("name"): el for el in mv}
    vr = {name: el.get("valueReference") for name, el in by_name.items()}
    missing = [v.name for v in plant.states + plant.inputs + plant.parameters + plant.outputs if v.name not in vr]
    if missing:
        raise ExportError(f"{path}: CasADi did not export the variables {missing}")

    # CasADi writes start values with 6 significant digits (0.0189018 for 0.01890178690344062): an importer that
    # applies them, as FMI tools do, would simulate another plant than the binary's own start values
    for v in plant.parameters:
        by_name[v.name].set("start", repr(float(v.value)))
    for v in plant.states:
        by_name[v.name].set("start", repr(float(v.start)))

    independent = next((el for el in mv if el.get("causality") == "independent"), None)
    if independent is not None:
        independent.set("unit", "s")
        independent.set("description", "simulation time")
        if time_vr is not None:     # the one the patched fmi3GetFloat64 answers (_patch_wrapper)
            independent.set("valueReference", str(time_vr))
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
                         description="errors: a value refused by fmi3SetFloat64, a call not allowed in the "
                                     "instance's state or with wrong arguments, an instantiationToken of another build")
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
    old = root.find("Annotations")
    if old is not None:
        root.remove(old)
    root.append(record_annotation(plant, "3.0"))    # after <ModelStructure>: what the FMU was exported from
    etree.indent(tree, space="    ")
    tree.write(str(path), xml_declaration=True, encoding="UTF-8", pretty_print=True)


def repair_build_description(path: Path) -> None:
    """sources/buildDescription.xml lists the source files an importer compiles (FMI 3.0 section 2.5.1): CasADi lists
    its header among them, and a build that compiles each listed file (as the standard reads) failed at the link
    ("LWR4PlusPitch_me.h.o: file not recognized"). The header stays in sources/, found beside the .c files."""
    tree = etree.parse(str(path))
    for el in tree.iter("SourceFile"):
        if el.get("name", "").endswith(".h"):
            el.getparent().remove(el)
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
            time_vr = _patch_wrapper(work_dir / f"{identifier}_wrap.c", work_dir / "modelDescription.xml", plant.name)
            files = dae.compile_fmu(files, {
                "include_dirs": [str(FMPY_HEADERS)],
                # only the FMI functions are exported (fmi3Functions.h gives them default visibility), and the
                # binary's own calls bind to its own definitions (-Bsymbolic, e.g. fmi3Reset inside
                # fmi3InstantiateModelExchange): loaded with RTLD_GLOBAL after another CasADi FMU, CasADi's global
                # names (evaluate, start, x_vr, ...) and the fmi3 functions it calls bound to the other FMU's, which
                # computed its own equations on this one's memory
                "compiler_options": {"flags": ["-O2", "-fvisibility=hidden"], "linker_flags": ["-lm", "-Wl,-Bsymbolic"]},
            })
            repair_model_description(work_dir / "modelDescription.xml", plant, time_vr)
            repair_build_description(work_dir / "buildDescription.xml")
            packed = dae.pack_fmu(files, {"path": str(Path(fmu_path).resolve())})
            normalise_permissions(Path(packed))
        except RuntimeError as exc:
            if isinstance(exc, ExportError):
                raise
            # CasADi catches an interrupt in its compiler call and fails ("Compilation failed"): the interrupt, not
            # an export failure (atomicdir.sigterm_as_interrupt recorded it)
            raise_pending_interrupt()
            raise ExportError(f"{fmu_path}: CasADi could not export the ME FMU: {exc}") from None
    return Path(packed)
