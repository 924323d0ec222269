"""The plant side of the master: a plant FMU stepped at the 1 ms communication step with fmpy.

Two FMU kinds are supported, behind one interface (`PlantSide`):

- FMI 2.0 Co-Simulation (`CoSimulationPlant`): the FMU integrates itself
  (`fmi2DoStep`, RK4 inside for the project's own export).
- FMI 3.0 or FMI 2.0 Model Exchange (`ModelExchangePlant`): the master integrates, with
    * `rk4`        fixed-step RK4, `substeps` per 1 ms, the loop in C (`rk4_kernel.c`)
                   over the FMU's own functions: one Python call per step;
    * `rk4-python` the same RK4 with one fmpy call per derivative (slow; for comparison);
    * `cvode`      fmpy's SUNDIALS CVode (BDF), re-initialised at every step because the
                   zero-order-held input jumps there; `rtol` sets the tolerance.

An FMI 2.0 FMU with both interfaces (the project's `_cs.fmu`, a Modelica tool's "me_cs" export) runs
as Co-Simulation unless the Model Exchange is asked for (`open_plant`'s `interface`; `[run] interface`).

Plant variables are reached through a name mapping (`[plant]` of the config),
so an FMU of the same plant from another tool plugs in; an FMU that lacks a
mapped variable is refused with the list of what is missing. The FMU is
unzipped and instantiated once; `reset()` re-initialises the same instance
for the next run (fmi2Reset / fmi3Reset). Its binary is checked before it is
loaded (`export.binary`: a truncated ELF file would kill the process with
SIGBUS in dlopen), and the unzipped copy is removed by `close()`, on every
failure of the load, and at the latest when the object is collected or the
process exits. Per step the Python side does three
ctypes calls (set inputs, step, get outputs) with preallocated value
references and buffers.

Interface (`PlantSide`):
    reset(parameters: {fmu parameter name: value}, start: {fmu variable: value})
    set_inputs(u)   u (n_in,) held over the next step          [N.m]
    step()          advance time by h; `outputs` is refreshed
    outputs         float64 buffer in the order of `output_names`
    time, h, close()
"""
from __future__ import annotations

import contextlib
import ctypes
import io
import math
import shutil
import sys
import tempfile
import weakref
from ctypes import POINTER, c_double, c_uint32
from pathlib import Path

import numpy as np

from export.binary import BinaryError, check_binary, platform_binary, restored_cwd

from .native import rk4_library


class FmuError(RuntimeError):
    """An FMU that cannot be used: missing, corrupt, of the wrong kind, or lacking variables."""


class SimulationDiverged(RuntimeError):
    pass


class FmuCallFailed(RuntimeError):
    """An FMU call that failed during the run (its outputs not read after a step): a failed simulation (exit 3,
    its partial log kept), not bad input, which FmuError is (the same call failing before the run)."""


class ProbeNotApplicable(FmuError):
    """The FMU's equations cannot be probed at a point of one's choosing the way its kind allows (a Co-Simulation
    FMU whose initialisation moves the states it is given): a reason to run it unprobed, not a fault."""


def description_error(path: Path, exc: BaseException) -> FmuError:
    """The error for an FMU whose modelDescription.xml fmpy cannot read (`exc`), in one line: what is wrong with the
    file where the export's own reader can tell (export.verify: not a zip, not XML, not FMI 2.0 or 3.0, a
    <ModelStructure> that contradicts the variables), the schema's problems joined, else fmpy's own exception.
    Why: fmpy's bare "IndexError: list index out of range" or "int() argument must be ... not 'NoneType'" name
    nothing, and its ValidationError lists one problem per line."""
    from fmpy.model_description import ValidationError

    from export.errors import ExportError
    from export.verify import open_fmu, structure_problems

    lead = f"FMU {path} is corrupt or not an FMU"
    try:
        zf, root = open_fmu(path)
    except ExportError as e:
        return FmuError(f"FMU {e}")
    zf.close()
    if isinstance(exc, ValidationError):
        problems = [str(p).strip().rstrip(".") for p in exc.problems]
    else:
        problems = structure_problems(root)
    if not problems:
        return FmuError(f"{lead}: {type(exc).__name__}: {exc}")
    shown = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
    return FmuError(f"{lead}: its modelDescription.xml has {len(problems)} problem{'s' if len(problems) != 1 else ''}"
                    f": {shown}")


_P_DOUBLE = POINTER(c_double)
_P_UINT = POINTER(c_uint32)


def _pointer(arr: np.ndarray, ptype):
    return arr.ctypes.data_as(ptype)


def _bare(fn, argtypes):
    """The same C function as fmpy's `fn`, with address (int) arguments instead of typed pointers."""
    addr = ctypes.cast(fn, ctypes.c_void_p).value
    return ctypes.CFUNCTYPE(ctypes.c_int, *argtypes)(addr)


class PlantSide:
    """Common part: variable lookup with the name mapping, buffers (see module docstring)."""

    kind = "abstract"

    def _outputs_failed(self, call: str, during_run: bool = False) -> FmuError | FmuCallFailed:
        """The error of a failed read of the outputs, naming those that fail when read alone (a value reference
        of modelDescription.xml that the binary does not have): the message had named no variable."""
        read = getattr(self.fmu, "getFloat64", None) or self.fmu.getReal
        failing = []
        for name, vr in zip(self.output_names, self._vr_out):
            try:
                read([int(vr)])
            except Exception:  # noqa: BLE001 - fmpy raises on an error status
                failing.append(f"{name} (value reference {int(vr)})")
        which = (f": {', '.join(failing)} cannot be read (a value reference its binary does not have? export it "
                 "again)" if failing else "")
        return (FmuCallFailed if during_run else FmuError)(
            f"FMU {self.path}: {call} of the outputs failed at t = {self.time:g} s{which}")

    def __init__(self, path: Path, input_names: list[str], output_names: list[str], h: float,
                 expected_model: str | None = None, expected_states: int | None = None,
                 mapped: dict[str, tuple[str, list[str]]] | None = None, reserved=()):
        from fmpy import read_model_description

        self.path = Path(path)
        self.h = float(h)
        self.input_names = list(input_names)
        self.output_names = list(output_names)
        _check_fmu_file(self.path)
        try:
            self.md = read_model_description(str(self.path), validate=True)
        except Exception as exc:  # noqa: BLE001 - whatever fmpy raises on a file it cannot read
            raise description_error(self.path, exc) from exc
        self.variables = {v.name: v for v in self.md.modelVariables}
        if expected_model and self.md.modelName != expected_model:
            # another tool may name the model otherwise (its own name, no package): the config accepts it by name,
            # and the checks of the FMU against the Modelica source (cosim/run.py) still run
            raise FmuError(f"FMU {self.path} contains model '{self.md.modelName}', the co-simulation expects "
                           f"'{expected_model}' ([plant] fmu_model_name, by default [plant] model). If it is that "
                           f"plant exported by another tool under another name, set [plant] fmu_model_name = "
                           f"\"{self.md.modelName}\" in the co-simulation config (its parameters' start values and its equations are "
                           "still compared with the model's)")
        self.expected_states = expected_states
        self._mapped, self._reserved = mapped, frozenset(reserved)   # checked by _setup_buffers (require_mapped)
        self.time = 0.0
        self.fmu = None
        self._initialised = False
        self._touched = False   # a value was set since the instance was made or reset: reset it before the next use
        self._unzipdir = None
        self._remove_unzipdir = None

    # --- variables ------------------------------------------------------------
    def require(self, names: list[str], role: str) -> None:
        missing = [n for n in names if n not in self.variables]
        if missing:
            raise FmuError(
                f"FMU {self.path} ({self.md.modelName}, {self.kind}) lacks the {role} variables "
                f"{', '.join(missing)}; fix the name mapping in the [plant] section of the config")

    def require_mapped(self, mapped: dict[str, tuple[str, list[str]]], reserved=frozenset()) -> None:
        """Every FMU variable that the config's name mapping names, by its field ({"[plant] q": ("output", [...]),
        ...}), checked at once: FmuError listing every missing one under its field (one at a time, a second run
        named the next), with the FMU's likeliest names for it. The kind ("input", "output", "parameter", or
        "state" for a continuous state) only picks the candidates: the FMU's variables of that kind that neither
        the mapping names nor `reserved` holds (the parameters that map to themselves, by default), closest first
        (`_likeness`), a second one only if about as close."""
        states = set(self.state_names())
        named = {n for _, wanted in mapped.values() for n in wanted} | set(reserved)
        said = []
        for where, (kind, wanted) in mapped.items():
            missing = list(dict.fromkeys(n for n in wanted if n not in self.variables))
            if not missing:
                continue
            free = [v for v, var in self.variables.items() if v not in named
                    and (v in states if kind == "state" else var.causality == kind)]
            def likeliest(n):
                score = {v: _likeness(n, v) for v in free}
                ranked = sorted(free, key=lambda v: -score[v])
                close = [v for v in ranked[:2] if score[v] >= max(0.5, score[ranked[0]] - 0.1)]
                # no name alike, but only a few left of that kind: one of them is likely it (q1 exported as theta1)
                return (f" (the FMU has {', '.join(close)})" if close else
                        f" (the FMU's {kind}s that the mapping does not name: {', '.join(free)})" if 0 < len(free) <= 3
                        else "")
            said.append(f"{where}: " + ", ".join(n + likeliest(n) for n in missing))
        if said:
            raise FmuError(f"FMU {self.path} ({self.md.modelName}, {self.kind}) lacks variables that the config's "
                           f"[plant] name mapping names: {'; '.join(said)}. Fix the mapping in the [plant] section of "
                           "the config, or, for a quantity of the model that is not exported (an FMU has the "
                           "model's states, inputs, outputs and parameters: a spring torque is none of them), "
                           "declare it an output of the Modelica model and export again")

    @property
    def instantiated_once_only(self) -> bool:
        """The FMU declares canBeInstantiatedOnlyOncePerProcess for the interface this side runs: no second instance
        of it (the probe's) in this process."""
        interface = self.md.coSimulation if isinstance(self, CoSimulationPlant) else self.md.modelExchange
        return bool(interface.canBeInstantiatedOnlyOncePerProcess)

    def state_names(self) -> list[str]:
        """The FMU's continuous states in the order of its state vector: the variables of which the derivatives
        of <ModelStructure> are the derivatives, in their order (FMI 2.0 section 2.2.8, FMI 3.0 section 2.4.8)."""
        return [d.variable.derivative.name for d in self.md.derivatives]

    def value_references(self, names: list[str]) -> np.ndarray:
        return np.array([self.variables[n].valueReference for n in names], dtype=np.uint32)

    def _setup_buffers(self):
        if self._mapped:    # after the FMU's kind and structure were found fitting (each subclass's checks)
            self.require_mapped(self._mapped, self._reserved)
        self.require(self.input_names, "input")
        self.require(self.output_names, "output")
        self._vr_in = self.value_references(self.input_names)
        self._vr_out = self.value_references(self.output_names)
        self.inputs = np.zeros(len(self.input_names))
        self.outputs = np.zeros(len(self.output_names))
        self._p_vr_in, self._p_in = _pointer(self._vr_in, _P_UINT), _pointer(self.inputs, _P_DOUBLE)
        self._p_vr_out, self._p_out = _pointer(self._vr_out, _P_UINT), _pointer(self.outputs, _P_DOUBLE)

    def _load(self, fmu_class, model_identifier: str) -> None:
        """Unzip the FMU, check its binary, load and instantiate it (self.fmu). The caller runs close() if this
        or anything after it in __init__ fails, which removes the unzipped copy."""
        from fmpy import extract

        self._unzipdir = tempfile.mkdtemp(prefix="fmu-plant-")
        # removes the copy on close(), or at the latest when this object is collected or the process exits
        self._remove_unzipdir = weakref.finalize(self, shutil.rmtree, self._unzipdir, ignore_errors=True)
        try:
            extract(str(self.path), unzipdir=self._unzipdir)
        except Exception as exc:  # noqa: BLE001 - any unzip failure is a corrupt FMU
            raise FmuError(f"FMU {self.path}: cannot extract: {exc}") from exc
        member = platform_binary(self.md.fmiVersion, model_identifier)  # the file fmpy's class loads
        try:
            check_binary(Path(self._unzipdir) / member, self.path, member)
        except BinaryError as exc:
            raise FmuError(str(exc)) from None
        logged = io.StringIO()
        try:
            with restored_cwd():
                self.fmu = fmu_class(guid=self.md.guid, unzipDirectory=self._unzipdir,
                                     modelIdentifier=model_identifier, instanceName="plant")
            # fmpy's logger prints the FMU's messages: kept here, so that a refused instantiation (a GUID of
            # another build) says why in its own paragraph, not only in a line above fmpy's generic "Failed to
            # instantiate model". Not our own callbacks: fmpy's message formatting keeps one logger per process
            with contextlib.redirect_stdout(logged):
                self.fmu.instantiate()
        except Exception as exc:
            said = [line.strip() for line in logged.getvalue().splitlines() if line.strip()]
            raise FmuError(f"FMU {self.path}: cannot load/instantiate: {exc}"
                           + (f" (the FMU logged: {'; '.join(said[-4:])})" if said else "")) from exc
        finally:
            sys.stdout.write(logged.getvalue())     # printed, as before

    def _reset_and_set(self, parameters: dict[str, float], start: dict[str, float], set_values) -> None:
        """Common start of reset(): check the names, reset a used instance, set parameters and start values.

        set_values is the FMI version's real setter (fmi2 setReal / fmi3 setFloat64).
        """
        self._check_settable(list(parameters), "parameter")
        self._check_settable(list(start), "start")
        self._check_declared_ranges({**start, **parameters})
        if self._touched:
            self.fmu.reset()
        # from here on the instance needs a reset before it is used again, even if this fails: an FMU that took
        # some values and refused one (an error status) still holds them
        self._touched = True
        names = list(parameters) + list(start)
        if names:
            set_values(list(self.value_references(names)), [float(parameters.get(n, start.get(n))) for n in names])

    def parameter_start(self, name: str) -> float | None:
        """The start value that the FMU's modelDescription declares for parameter `name`, None if it declares none
        (or has no such parameter)."""
        v = self.variables.get(name)
        if v is None or v.causality != "parameter" or v.start in (None, ""):
            return None
        try:
            return float(v.start)
        except (TypeError, ValueError):
            return None

    def plant_record(self) -> dict | None:
        """The record of the plant this FMU was exported from (export/plant_record.py, model/provenance.py), None
        for an FMU without one (another tool's); FmuError if it is there but unreadable."""
        from export.errors import ExportError
        from export.plant_record import read_record
        from export.verify import open_fmu

        try:    # the export's own reader, as description_error's
            zf, root = open_fmu(self.path)
            zf.close()
            return read_record(root)
        except (ExportError, ValueError) as exc:
            raise FmuError(f"FMU {self.path}: its plant record cannot be read: {exc}") from None

    def check_tunable(self, names: list[str]) -> None:
        """FmuError unless every name is a parameter that may be set during the run (variability="tunable"):
        a payload released mid-run (cosim/payload_release.py)."""
        self.require(names, "parameter")
        fixed = [f"{n} (causality {self.variables[n].causality}, variability {self.variables[n].variability})"
                 for n in names if self.variables[n].causality != "parameter"
                 or self.variables[n].variability != "tunable"]
        if fixed:
            raise FmuError(f"FMU {self.path}: {fixed} cannot be set during the run (a tunable parameter is needed)")

    def _check_declared_ranges(self, values: dict[str, float]) -> None:
        """FmuError naming every value outside its variable's min/max in the FMU's modelDescription: the FMU
        would refuse it mid-run (ours do) or, from another tool, simulate a plant that is none."""
        bad = []
        for name, val in values.items():
            v = self.variables[name]
            lo = float(v.min) if v.min is not None else -math.inf
            hi = float(v.max) if v.max is not None else math.inf
            if not math.isfinite(float(val)):  # inside an unbounded range, but no value of a plant
                bad.append(f"{name} = {float(val):g} is not a finite number")
            elif not lo <= float(val) <= hi:
                bad.append(f"{name} = {float(val):g} outside [{lo:g}, {hi:g}]")
        if bad:
            raise FmuError(f"FMU {self.path} ({self.md.modelName}): values not finite or outside the ranges its "
                           f"modelDescription declares: {'; '.join(bad)}")

    def _check_settable(self, names: list[str], role: str) -> None:
        self.require(names, role)
        fixed = [n for n in names if self.variables[n].variability == "constant" or self.variables[n].causality == "calculatedParameter"]
        if fixed:
            raise FmuError(f"FMU {self.path}: {role} variables {fixed} cannot be set (constant or calculated)")

    def close(self):
        """Free the instance and the library, then remove the unzipped copy (safe to call more than once, and on
        a partly loaded FMU)."""
        fmu, self.fmu = self.fmu, None
        if fmu is not None:
            try:
                if self._initialised:
                    fmu.terminate()
                if fmu.component:
                    fmu.freeInstance()   # the instance, then the library
                else:
                    fmu.freeLibrary()    # instantiation failed: fmiFreeInstance(NULL) is not safe in every FMU
            except Exception:  # noqa: BLE001 - closing a broken instance must not mask the real error
                pass
        if self._remove_unzipdir is not None:
            self._remove_unzipdir()
            self._unzipdir = None


class CoSimulationPlant(PlantSide):
    """FMI 2.0 Co-Simulation FMU (the FMU's own solver)."""

    kind = "FMI 2.0 Co-Simulation"
    integrator = "fmu"

    def __init__(self, path, input_names, output_names, h, **kw):
        super().__init__(path, input_names, output_names, h, **kw)
        from fmpy.fmi2 import FMU2Slave

        if self.md.fmiVersion != "2.0" or self.md.coSimulation is None:
            raise FmuError(f"FMU {self.path} is FMI {self.md.fmiVersion} without FMI 2.0 Co-Simulation; "
                           f"use --fmu with the _cs.fmu, or the ME FMU through ModelExchangePlant")
        self._setup_buffers()
        try:
            self._load(FMU2Slave, self.md.coSimulation.modelIdentifier)
            f = self.fmu._functions
            self._set_real, self._do_step, self._get_real = f["fmi2SetReal"], f["fmi2DoStep"], f["fmi2GetReal"]
            self._c = self.fmu.component
            self._n_in, self._n_out = len(self.inputs), len(self.outputs)
        except BaseException:
            self.close()  # no unzipped copy left behind by a failed load
            raise

    def reset(self, parameters: dict[str, float], start: dict[str, float],
              inputs: dict[str, float] | None = None) -> None:
        """Reset, set the parameters and start values, initialise; `inputs` (FMU name -> value) are set in
        Initialization Mode, where FMI 2.0 CS allows them (section 4.2.4), not before it."""
        fmu = self.fmu
        if inputs:
            self._check_declared_ranges(inputs)
        self._reset_and_set(parameters, start, fmu.setReal)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        if inputs:
            fmu.setReal(list(self.value_references(list(inputs))), [float(v) for v in inputs.values()])
        fmu.exitInitializationMode()
        self._initialised = True
        self.time = 0.0
        self._read_outputs()

    probe_how = " (read after an initialisation at each point)"    # how evaluate_at evaluates, for plant_source

    def evaluate_at(self, parameters: dict[str, float], states: list[dict[str, float]], inputs: np.ndarray,
                    outputs: list[str]) -> tuple[list[dict[str, float]], np.ndarray]:
        """As ModelExchangePlant.evaluate_at, for a Co-Simulation FMU, which has no state setter after its
        initialisation: at each point a reset, the `parameters` and the point's states set as start values, its
        inputs in Initialization Mode, then after the initialisation fmi2GetReal of its state derivatives (the
        variables of <ModelStructure> <Derivatives>) and of the FMU variables `outputs`; no step.
        ProbeNotApplicable if the initialisation moved a state off the value set (an FMU that computes its initial
        state: its derivatives would be of another point), fmpy's FMICallException or FmuError if the FMU refuses
        a value or a call. The next reset() resets the instance."""
        names = self.state_names()
        vr = [d.variable.valueReference for d in self.md.derivatives] + list(self.value_references(names))
        vr_y = list(self.value_references(outputs))
        derivatives, y = [], []
        for row, u in zip(states, np.asarray(inputs, dtype=float)):
            self.reset(parameters, {n: row[n] for n in names}, dict(zip(self.input_names, u.tolist())))
            values = self.fmu.getReal(vr + vr_y)
            moved = [f"{n} = {v:.17g} set, {got:.17g} after the initialisation" for n, v, got
                     in zip(names, (row[n] for n in names), values[len(names):2 * len(names)])
                     if abs(got - v) > 1e-12 * (1.0 + abs(v))]
            if moved:
                raise ProbeNotApplicable(f"its initialisation moves the states it was given: {'; '.join(moved)}")
            derivatives.append(dict(zip(names, values[:len(names)])))
            y.append(values[2 * len(names):])
        return derivatives, np.array(y, dtype=float).reshape(len(y), len(vr_y))

    def set_parameters(self, values: dict[str, float]) -> None:
        """Tunable parameters (check_tunable), set between two communication steps (FMI 2.0 CS)."""
        self._check_declared_ranges(values)
        try:
            self.fmu.setReal(list(self.value_references(list(values))), [float(v) for v in values.values()])
        except Exception as exc:    # noqa: BLE001 - fmpy raises on an error status
            raise FmuError(f"FMU {self.path}: fmi2SetReal of the parameters {values} refused at t = {self.time:g} s "
                           f"({exc})") from exc

    def _read_outputs(self):
        if self._get_real(self._c, self._p_vr_out, self._n_out, self._p_out) > 1:
            raise self._outputs_failed("fmi2GetReal")

    def set_inputs(self, u: np.ndarray) -> None:
        self.inputs[:] = u
        if self._set_real(self._c, self._p_vr_in, self._n_in, self._p_in) > 1:
            raise FmuError(f"FMU {self.path}: fmi2SetReal failed at t = {self.time}")

    def step(self) -> None:
        status = self._do_step(self._c, self.time, self.h, 1)
        if status > 1:
            raise SimulationDiverged(f"the simulation diverged: FMU {self.path}: fmi2DoStep from t = {self.time:.4f} s "
                                     f"returned status {status} (non-finite state or integrator failure)")
        self.time += self.h
        if self._get_real(self._c, self._p_vr_out, self._n_out, self._p_out) > 1:   # an FMU of another tool may fail
            raise self._outputs_failed("fmi2GetReal", during_run=True)

    def raw_calls(self):
        """(fn, head, tail) triples for set_inputs, step and get_outputs as bare C calls on the FMU's own
        functions (fmi2SetReal, fmi2DoStep, fmi2GetReal), called fn(*head, X, *tail) with X the buffer
        address (set/get) or the time (step); used by cosim/fast_loop.py."""
        dll, c, h = self.fmu.dll, self._c, self.h
        set_real = _bare(dll.fmi2SetReal, [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p])
        do_step = _bare(dll.fmi2DoStep, [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int])
        get_real = _bare(dll.fmi2GetReal, [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p])
        vr_in, n_in, vr_out, n_out = self._vr_in.ctypes.data, self._n_in, self._vr_out.ctypes.data, self._n_out
        return ((set_real, (c, vr_in, n_in), ()), (do_step, (c,), (h, 1)), (get_real, (c, vr_out, n_out), ()))


class ModelExchangePlant(PlantSide):
    """FMI 3.0 or FMI 2.0 Model Exchange FMU with a master-side integrator (module docstring). The two versions
    differ here only in names (`_API`) and in their set and get calls (FMI 3.0 passes the number of values too):
    the same integrators, the same C kernel (the functions it calls have the same signatures in both)."""

    kind = "Model Exchange"     # with its FMI version, once the FMU is read ("FMI 2.0 Model Exchange")
    INTEGRATORS = ("rk4", "rk4-python", "cvode")
    # by FMI version: the C functions this class calls directly, and the names of fmpy's methods it calls that
    # differ between the versions (the others have the same names)
    _API = {"2": dict(set="fmi2SetReal", get="fmi2GetReal", set_time="fmi2SetTime", set_x="fmi2SetContinuousStates",
                      get_x="fmi2GetContinuousStates", get_dx="fmi2GetDerivatives",
                      set_values="setReal", get_values="getReal", derivatives="getDerivatives",
                      update_discrete_states="newDiscreteStates"),
            "3": dict(set="fmi3SetFloat64", get="fmi3GetFloat64", set_time="fmi3SetTime",
                      set_x="fmi3SetContinuousStates", get_x="fmi3GetContinuousStates",
                      get_dx="fmi3GetContinuousStateDerivatives",
                      set_values="setFloat64", get_values="getFloat64", derivatives="getContinuousStateDerivatives",
                      update_discrete_states="updateDiscreteStates")}

    def __init__(self, path, input_names, output_names, h, integrator: str = "rk4", substeps: int = 2,
                 rtol: float = 1e-8, **kw):
        super().__init__(path, input_names, output_names, h, **kw)
        self.fmi = self.md.fmiVersion.split(".")[0]
        if self.fmi not in self._API or self.md.modelExchange is None:
            raise FmuError(f"FMU {self.path} is FMI {self.md.fmiVersion} without FMI 3.0 or 2.0 Model Exchange")
        self.kind = f"FMI {self.fmi}.0 Model Exchange"
        if self.fmi == "2":
            from fmpy.fmi2 import FMU2Model as fmu_class
        else:
            from fmpy.fmi3 import FMU3Model as fmu_class
        if integrator not in self.INTEGRATORS:
            raise ValueError(f"integrator '{integrator}' unknown for a Model-Exchange FMU; choose one of {self.INTEGRATORS}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.integrator, self.substeps, self.rtol = integrator, int(substeps), float(rtol)
        self.nx = self.md.numberOfContinuousStates
        if self.expected_states is not None and self.nx != self.expected_states:
            raise FmuError(f"FMU {self.path} has {self.nx} continuous states, the plant has {self.expected_states}")
        if self.md.numberOfEventIndicators:
            raise FmuError(f"FMU {self.path} has {self.md.numberOfEventIndicators} event indicators; "
                           "the master supports only event-free plants")
        self._setup_buffers()
        try:
            self._load(fmu_class, self.md.modelExchange.modelIdentifier)
            self._bind()
        except BaseException:
            self.close()  # no unzipped copy left behind by a failed load
            raise

    def _bind(self) -> None:
        """The FMU's functions, buffers and the integrator's kernel, once the FMU is instantiated."""
        f, api = self.fmu._functions, self._API[self.fmi]
        self._set_f64, self._get_f64 = f[api["set"]], f[api["get"]]
        self._set_time, self._set_x = f[api["set_time"]], f[api["set_x"]]
        self._get_x, self._get_dx = f[api["get_x"]], f[api["get_dx"]]
        self._c = self.fmu.component
        self._n_in, self._n_out = len(self.inputs), len(self.outputs)
        # FMI 3.0's fmi3SetFloat64 and fmi3GetFloat64 take the number of values after the values, FMI 2.0's not
        self._in_tail, self._out_tail = ((self._n_in,), (self._n_out,)) if self.fmi == "3" else ((), ())
        self.x = np.zeros(self.nx)
        self._p_x = _pointer(self.x, _P_DOUBLE)
        self._k = np.zeros((5, self.nx))
        self._p_k = [_pointer(self._k[i], _P_DOUBLE) for i in range(5)]
        # an FMU that declares needsCompletedIntegratorStep (FMI 2.0: not completedIntegratorStepNotNeeded) is told
        # of every completed integrator step (FMI 3.0 section 3.2.3, FMI 2.0 section 3.2.2): after each RK4 sub-step,
        # after each CVode step of 1 ms; the C kernel then steps one
        # sub-step per call, and the compiled-tick loop, which cannot call it, is not used (raw_calls)
        self.needs_completed_step = bool(self.md.modelExchange.needsCompletedIntegratorStep)
        self._kernel = rk4_library() if self.integrator == "rk4" else None
        if self.integrator == "rk4" and self._kernel is None:
            self.integrator = "rk4-python"  # no C compiler: same method, slower
        if self._kernel is not None:
            addr = lambda name: ctypes.cast(getattr(self.fmu.dll, name), ctypes.c_void_p).value  # noqa: E731
            self._kernel_args = (addr(api["set_time"]), addr(api["set_x"]), addr(api["get_dx"]))
            self._kernel_fn = self._kernel.me_rk4_step
        self._cvode = None

    def _fmpy(self, method: str):
        """fmpy's method of this FMI version, by its `_API` key (looked up at each call)."""
        return getattr(self.fmu, self._API[self.fmi][method])

    def _set_values(self, vrs: list[int], values: list[float]) -> None:
        """fmpy's setter of real values by value references (lists), for what is not per tick."""
        self._fmpy("set_values")(vrs, values)

    def _get_values(self, vrs: list[int]) -> list[float]:
        return self._fmpy("get_values")(vrs)

    def reset(self, parameters: dict[str, float], start: dict[str, float]) -> None:
        fmu = self.fmu
        self._reset_and_set(parameters, start, self._set_values)
        if self.fmi == "2":
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
        else:
            fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        self._event_iteration("at initialisation")     # none expected for this plant
        fmu.enterContinuousTimeMode()
        self._initialised = True
        self.time = 0.0
        self._get_x(self._c, self._p_x, self.nx)
        self._get_f64(self._c, self._p_vr_out, self._n_out, self._p_out, *self._out_tail)
        if self.integrator == "cvode":
            self._make_cvode()

    probe_how = ""      # evaluate_at sets the states in Continuous-Time Mode, as an integrator does

    def evaluate_at(self, parameters: dict[str, float], states: list[dict[str, float]], inputs: np.ndarray,
                    outputs: list[str]) -> tuple[list[dict[str, float]], np.ndarray]:
        """The FMU's own equations evaluated at chosen points: with the `parameters` (FMU name -> value) set by
        reset(), at each row of `states` (FMU state name -> value, every state of `state_names`) and of `inputs`
        (rows in the order of the mapped inputs), der(x) = f(x, u, p) as {state name: derivative} and the FMU
        variables `outputs` (a row each). The next reset() resets the instance (FMI 3.0 fmi3Reset: every variable
        back to its start; FMI 2.0: fmi2Reset). FmuError or fmpy's FMICallException if the FMU refuses a value or a
        call."""
        names = self.state_names()
        self.reset(parameters, {})
        vr_y = list(self.value_references(outputs))
        derivatives, y = [], []
        for row, u in zip(states, np.asarray(inputs, dtype=float)):
            self.x[:] = [row[n] for n in names]
            self.set_inputs(u)
            status = self._deriv(0.0, self._p_x, self._p_k[0])
            if status > 1:
                raise FmuError(f"FMU {self.path}: its derivatives cannot be evaluated at the probe point "
                               f"{dict(zip(names, self.x.tolist()))} (FMI status {status})")
            derivatives.append(dict(zip(names, self._k[0].tolist())))
            y.append(self._get_values(vr_y) if vr_y else [])
        return derivatives, np.array(y, dtype=float).reshape(len(y), len(vr_y))

    def set_parameters(self, values: dict[str, float]) -> None:
        """Tunable parameters (check_tunable), set in Event Mode (FMI 3.0 and 2.0 ME: not in Continuous-Time Mode),
        then back to Continuous-Time Mode; the master's state x is unchanged (it sets it at every derivative)."""
        self._check_declared_ranges(values)
        fmu = self.fmu
        fmu.enterEventMode()
        self._set_values(list(self.value_references(list(values))), [float(v) for v in values.values()])
        self._event_iteration(f"after its parameters {values} were set at t = {self.time:g} s")
        fmu.enterContinuousTimeMode()

    def _event_iteration(self, when: str) -> None:
        """fmi3UpdateDiscreteStates (FMI 2.0: fmi2NewDiscreteStates) until the FMU needs no more (Event Mode);
        FmuError if it asks to terminate."""
        while True:
            need_update, terminate, *_ = self._fmpy("update_discrete_states")()
            if terminate:
                raise FmuError(f"FMU {self.path} asked to terminate {when}")
            if not need_update:
                break

    def set_inputs(self, u: np.ndarray) -> None:
        self.inputs[:] = u
        if self._set_f64(self._c, self._p_vr_in, self._n_in, self._p_in, *self._in_tail) > 1:
            raise FmuError(f"FMU {self.path}: {self._API[self.fmi]['set']} failed at t = {self.time}")

    def step(self) -> None:
        t0 = self.time
        if self.integrator == "cvode":
            self._checked(self._cvode_step(t0), t0)
            if self.needs_completed_step:
                self._completed_integrator_step(t0 + self.h)
        elif not self.needs_completed_step:
            self._checked(self._rk4(t0, self.h, self.substeps), t0)
        else:   # one sub-step at a time, each reported to the FMU
            dt = self.h / self.substeps
            for j in range(self.substeps):
                self._checked(self._rk4(t0 + j * dt, dt, 1), t0 + j * dt)
                self._completed_integrator_step(t0 + (j + 1) * dt)
        self.time = t0 + self.h
        if self._get_f64(self._c, self._p_vr_out, self._n_out, self._p_out, *self._out_tail) > 1:
            raise self._outputs_failed(self._API[self.fmi]["get"], during_run=True)

    def _rk4(self, t0: float, h: float, n_sub: int) -> int:
        """`n_sub` RK4 steps over [t0, t0 + h] (the C kernel, or rk4-python); the FMI status."""
        if self._kernel is not None:
            return self._kernel_fn(self._c, *self._kernel_args, t0, h, n_sub, self.x.ctypes.data, self.nx,
                                   self._k.ctypes.data)
        return self._rk4_python(t0, h, n_sub)

    def _checked(self, status: int, t0: float) -> None:
        if status > 1:
            raise SimulationDiverged(f"the simulation diverged: FMU {self.path}: integration step from t = {t0:.4f} s "
                                     f"failed (FMI status {status})")

    def _completed_integrator_step(self, t: float) -> None:
        """fmi3CompletedIntegratorStep (fmi2CompletedIntegratorStep) at `t` (the FMU holds that time and state): an
        FMU that asks to terminate is an
        error; one that asks for Event Mode gets its event iteration there, and its states are read back (an event
        may re-initialise them)."""
        enter_event_mode, terminate = self.fmu.completedIntegratorStep(noSetFMUStatePriorToCurrentPoint=True)
        if terminate:
            raise FmuError(f"FMU {self.path} asked to terminate the simulation after its integrator step to t = {t:.4f} s")
        if enter_event_mode:
            self.fmu.enterEventMode()
            self._event_iteration(f"at the step event it asked for at t = {t:.4f} s")
            self.fmu.enterContinuousTimeMode()
            self._get_x(self._c, self._p_x, self.nx)

    # --- integrators without the C kernel ---------------------------------------
    def _deriv(self, t, x_ptr, k_ptr) -> int:
        s = self._set_time(self._c, t)
        s = max(s, self._set_x(self._c, x_ptr, self.nx))
        return max(s, self._get_dx(self._c, k_ptr, self.nx))

    def _rk4_python(self, t0: float, h: float, n_sub: int) -> int:
        x, k, pk = self.x, self._k, self._p_k
        dt = h / n_sub
        xs, pxs = k[4], pk[4]
        status = 0
        for j in range(n_sub):
            t = t0 + j * dt
            status = max(status, self._deriv(t, self._p_x, pk[0]))
            np.multiply(k[0], 0.5 * dt, out=xs); xs += x
            status = max(status, self._deriv(t + 0.5 * dt, pxs, pk[1]))
            np.multiply(k[1], 0.5 * dt, out=xs); xs += x
            status = max(status, self._deriv(t + 0.5 * dt, pxs, pk[2]))
            np.multiply(k[2], dt, out=xs); xs += x
            status = max(status, self._deriv(t + dt, pxs, pk[3]))
            x += dt / 6.0 * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3])
        status = max(status, self._set_time(self._c, t0 + h), self._set_x(self._c, self._p_x, self.nx))
        return status

    def _make_cvode(self):
        from fmpy.sundials import CVodeSolver

        fmu = self.fmu

        class _NoInput:
            def apply(self, t):
                pass

        self._cvode = CVodeSolver(
            nx=self.nx, nz=0, get_x=fmu.getContinuousStates, set_x=fmu.setContinuousStates,
            get_dx=self._fmpy("derivatives"),
            get_z=fmu.getEventIndicators,
            get_nominals=fmu.getNominalsOfContinuousStates, set_time=fmu.setTime, input=_NoInput(),
            startTime=0.0, maxStep=self.h, relativeTolerance=self.rtol, maxNumSteps=100000)

    def _cvode_step(self, t0) -> int:
        from atomicdir import raise_pending_interrupt

        try:
            self._cvode.reset(t0)  # the input jumped at t0 (zero-order hold)
            _, _, t = self._cvode.step(t0, t0 + self.h)
        except Exception:  # noqa: BLE001 - CVode failure = diverged step
            return 3
        finally:
            # a Ctrl-C or kill inside CVODE's ctypes callback is printed and swallowed there ("Exception ignored on
            # calling ctypes callback"), and the run went on to exit 0: raised again here
            raise_pending_interrupt()
        self._get_x(self._c, self._p_x, self.nx)
        return 0 if abs(t - (t0 + self.h)) < 1e-12 else 3

    def raw_calls(self):
        """As CoSimulationPlant.raw_calls, for the `rk4` integrator (C kernel); None for the others, and for an FMU
        that needs fmi3CompletedIntegratorStep / fmi2CompletedIntegratorStep after each sub-step (the compiled-tick
        loop does not call it)."""
        if self._kernel is None or self.needs_completed_step:
            return None
        dll, c, api = self.fmu.dll, self._c, self._API[self.fmi]
        io = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p] + [ctypes.c_size_t] * len(self._in_tail)
        set_f64 = _bare(getattr(dll, api["set"]), io)
        get_f64 = _bare(getattr(dll, api["get"]), io)
        n_in, n_out = self._n_in, self._n_out
        step_tail = (self.h, self.substeps, self.x.ctypes.data, self.nx, self._k.ctypes.data)
        return ((set_f64, (c, self._vr_in.ctypes.data, n_in), self._in_tail),
                (self._kernel_fn, (c, *self._kernel_args), step_tail),
                (get_f64, (c, self._vr_out.ctypes.data, n_out), self._out_tail))

    def close(self):
        self._cvode = None
        super().close()



def _likeness(a: str, b: str) -> float:
    """How alike two variable names are, 0..1: as strings, or as their sorted words (wrist.Ks and Ks_wrist are 1)."""
    import difflib
    import re

    def words(n):
        return " ".join(sorted(w.lower() for w in re.split(r"[^A-Za-z0-9]+|(?<=[A-Za-z])(?=[0-9])", n) if w))
    return max(difflib.SequenceMatcher(None, a, b).ratio(), difflib.SequenceMatcher(None, words(a), words(b)).ratio())


def _check_fmu_file(path: Path) -> None:
    if path.is_dir():
        raise FmuError(f"FMU {path} is a folder, not an .fmu file (an FMU is one zip archive, e.g. fmus/LWR4PlusPitch_cs.fmu)")
    if not path.is_file():
        raise FmuError(f"FMU {path} does not exist (build it with `make fmu`)")


INTERFACES = ("auto", "cs", "me")


def _interface_of(md, interface: str = "auto") -> str | None:
    """Which interface of the FMU (fmpy's model description `md`) the master runs: "cs" (FMI 2.0 Co-Simulation) or
    "me" (FMI 3.0 or FMI 2.0 Model Exchange), or None if it has not the one asked for. `interface` "auto": the
    Co-Simulation where the FMU has one, else its Model Exchange (as the config and the CLI say)."""
    cs = md.fmiVersion == "2.0" and md.coSimulation is not None
    me = md.modelExchange is not None and (md.fmiVersion == "2.0" or md.fmiVersion.startswith("3."))
    if interface not in INTERFACES:
        raise ValueError(f"interface '{interface}' unknown; choose one of {', '.join(INTERFACES)}")
    if cs and interface in ("cs", "auto"):
        return "cs"
    return "me" if me and interface in ("auto", "me") else None


def interfaces_of(md) -> str:
    """What the FMU offers, in words: 'FMI 2.0 (Model Exchange and Co-Simulation)'."""
    kinds = [k for k, v in (("Model Exchange", md.modelExchange), ("Co-Simulation", md.coSimulation)) if v is not None]
    return f"FMI {md.fmiVersion} ({' and '.join(kinds) or 'no interface'})"


def fmu_kind(path: Path, interface: str = "auto") -> str | None:
    """"cs" if the master runs the FMU as FMI 2.0 Co-Simulation, "me" if as FMI 3.0 or 2.0 Model Exchange
    (`interface`: "auto" takes the Co-Simulation of an FMU that has both; `_interface_of`), None if it cannot (the
    session then reports what is wrong with it)."""
    try:
        from fmpy import read_model_description

        md = read_model_description(str(path), validate=False)
    except Exception:  # noqa: BLE001 - the session reports a broken FMU properly
        return None
    return _interface_of(md, interface)


def open_plant(path: Path, input_names, output_names, h, integrator: str | None = None, substeps: int = 2,
               rtol: float = 1e-8, expected_model: str | None = None, expected_states: int | None = None,
               mapped: dict[str, tuple[str, list[str]]] | None = None, reserved=(), interface: str = "auto") -> PlantSide:
    """Open `path` as the right kind of plant side: CS for FMI 2.0 Co-Simulation (`integrator` None or "fmu"), ME +
    integrator for FMI 3.0 or 2.0 Model Exchange (`interface`, `_interface_of`: "auto" runs an FMU with both as
    CS)."""
    from fmpy import read_model_description

    path = Path(path)
    _check_fmu_file(path)
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # noqa: BLE001
        raise description_error(path, exc) from exc
    kw = dict(expected_model=expected_model, expected_states=expected_states, mapped=mapped, reserved=reserved)
    kind = _interface_of(md, interface)
    if kind == "cs" and integrator in (None, "fmu"):
        return CoSimulationPlant(path, input_names, output_names, h, **kw)
    if kind == "me" and integrator != "fmu":
        return ModelExchangePlant(path, input_names, output_names, h, integrator=integrator or "rk4",
                                  substeps=substeps, rtol=rtol, **kw)
    asked = {"auto": "", "cs": " as Co-Simulation (interface 'cs')", "me": " as Model Exchange (interface 'me')"}
    # the integrator only where it is what is wrong (a Co-Simulation FMU that has no Co-Simulation is wrong alone)
    how = ("" if interface == "cs" and kind != "cs" or integrator is None
           else " with its own integration (integrator 'fmu')" if integrator == "fmu" else f" with integrator '{integrator}'")
    also = ("; it has a Model Exchange interface too: interface 'me' runs that with a master integrator"
            if kind == "cs" and _interface_of(md, "me") == "me" else "")
    raise FmuError(f"FMU {path} is {interfaces_of(md)}, asked for{asked[interface]}{how}; the master runs "
                   f"FMI 2.0 Co-Simulation (its own integration, integrator 'fmu') or FMI 3.0 or 2.0 Model Exchange "
                   f"(integrators {', '.join(ModelExchangePlant.INTEGRATORS)}){also}")
