"""Cost of the FMUs' elementary calls: one ME derivative evaluation, one 1 ms CS step.

Measured four ways, so later work can see where time goes:
- raw C: export/c/fmi_call_timer.c dlopens the FMU binary and times the FMI
  calls in a loop (fmi3SetContinuousStates + fmi3GetContinuousStateDerivatives;
  fmi2DoStep of 1 ms = 4 internal RK4 steps at the default rk4.h = 0.25 ms);
- Python through fmpy's low-level FMU classes (ctypes, one call per evaluation), the ME derivative of both the
  FMI 3.0 ME FMU and the FMI 2.0 FMU's Model Exchange;
- for comparison, the same derivative from Python via plant.ode (CasADi VM),
  the model the planner evaluates.
Inputs: fmus/LWR4PlusPitch_me.fmu and _cs.fmu (`make fmu`). Output: printed
figures and ratios; nothing is asserted.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import contextmanager
from ctypes import POINTER, c_double
from pathlib import Path

import numpy as np

PROJECT_DIR = Path(__file__).resolve().parent.parent
MODEL = "LWRPitch.LWR4PlusPitch"
FMU_ME = PROJECT_DIR / "fmus" / "LWR4PlusPitch_me.fmu"
FMU_CS = PROJECT_DIR / "fmus" / "LWR4PlusPitch_cs.fmu"
START = {"q[1]": 0.4, "q[2]": -0.3, "q[3]": 0.2, "dq[1]": 0.5, "wrist.delta": 0.21, "tau1": 40.0, "tau3": 0.5}
COMM_STEP = 1e-3
# Both CS loops simulate the same 2 s from the same start, so they do the
# same floating-point work (trig argument reduction, e.g., costs more once
# an unbounded open-loop arm has spun up).
CS_STEPS = 2000


def best_of(fn, repeats=3) -> float:
    """Best wall time per call of fn() -> (n_calls, seconds)."""
    return min(t / n for n, t in (fn() for _ in range(repeats)))


@contextmanager
def fmu_instance(path: Path, fmu_class, interface: str):
    """An instantiated fmpy low-level FMU of `path` and its value references by name; freed and its unzipped
    folder removed afterwards (`interface`: the model description's "modelExchange" or "coSimulation")."""
    from fmpy import extract, read_model_description

    md = read_model_description(str(path))
    unzipdir = extract(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = fmu_class(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=getattr(md, interface).modelIdentifier,
                    instanceName="bench")
    try:
        fmu.instantiate()
        yield fmu, vr
        fmu.terminate()
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def python_me(n: int, fmi2: bool = False) -> float:
    """One derivative evaluation through fmpy: of the FMI 3.0 ME FMU, or (`fmi2`) of the FMI 2.0 FMU's Model
    Exchange (the same equations; fmi2SetContinuousStates + fmi2GetDerivatives)."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Model
    from fmpy.fmi3 import FMU3Model

    path = FMU_CS if fmi2 else FMU_ME
    nx = read_model_description(str(path)).numberOfContinuousStates
    with fmu_instance(path, FMU2Model if fmi2 else FMU3Model, "modelExchange") as (fmu, vr):
        if fmi2:
            fmu.setupExperiment(startTime=0.0)
            fmu.setReal([vr[k] for k in START], list(START.values()))
        else:
            fmu.setFloat64([vr[k] for k in START], list(START.values()))
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.enterContinuousTimeMode()
        get_dx = fmu.getDerivatives if fmi2 else fmu.getContinuousStateDerivatives
        x, dx = np.zeros(nx), np.zeros(nx)
        px, pdx = x.ctypes.data_as(POINTER(c_double)), dx.ctypes.data_as(POINTER(c_double))
        fmu.getContinuousStates(px, nx)

        def loop():
            t0 = time.perf_counter()
            for _ in range(n):
                fmu.setContinuousStates(px, nx)
                get_dx(pdx, nx)
            return n, time.perf_counter() - t0

        return best_of(loop)


def python_cs(n: int) -> float:
    from fmpy.fmi2 import FMU2Slave

    with fmu_instance(FMU_CS, FMU2Slave, "coSimulation") as (fmu, vr):
        def loop():
            fmu.reset()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setReal([vr[k] for k in START], list(START.values()))
            fmu.exitInitializationMode()
            t0 = time.perf_counter()
            for k in range(n):
                fmu.doStep(k * COMM_STEP, COMM_STEP)
            return n, time.perf_counter() - t0

        return best_of(loop)


def casadi_ode(n: int) -> float:
    from model import load_plant

    plant = load_plant(MODEL)
    x = np.array([START.get(v.name, v.start) for v in plant.states])
    u = np.array([START.get(v, 0.0) for v in plant.input_names])
    p = plant.parameter_vector()
    f = plant.ode

    def loop():
        t0 = time.perf_counter()
        for _ in range(n):
            f(x, u, p)
        return n, time.perf_counter() - t0

    return best_of(loop)


def raw_c(exe: Path, fmu: Path, n: int, step=None) -> float:
    from export.call_timer import run_call_timer

    return min(run_call_timer(exe, fmu, n, step=step, set_values=START).seconds_per_call for _ in range(3))


def fmt(seconds: float) -> str:
    return f"{seconds * 1e6:9.3f} us"


def main() -> int:
    from export.build import up_to_date
    from export.call_timer import build_call_timer

    missing = [p for p in (FMU_ME, FMU_CS) if not p.is_file()]
    if missing:
        print(f"missing {', '.join(map(str, missing))}: run `make fmu` first")
        return 1
    if not up_to_date(MODEL, FMU_ME.parent):
        print("note: fmus/ is older than its sources; figures are for the built FMUs (run `make fmu`)")
    with tempfile.TemporaryDirectory() as tmp:
        exe = build_call_timer(Path(tmp))
        c_me = raw_c(exe, FMU_ME, 200_000)
        c_cs = raw_c(exe, FMU_CS, CS_STEPS, step=COMM_STEP)
    py_me = python_me(20_000)
    py_me2 = python_me(20_000, fmi2=True)
    py_cs = python_cs(CS_STEPS)
    ca_ode = casadi_ode(20_000)
    print("FMU call costs (best of 3; wall time per call)")
    print("  ME derivative evaluation (set states + get derivatives)")
    print(f"    raw C (dlopen, FMI 3.0 calls)      {fmt(c_me)}")
    print(f"    Python via fmpy (ctypes)           {fmt(py_me)}   = {py_me / c_me:6.1f} x raw C")
    print(f"    the same, FMI 2.0 FMU's ME         {fmt(py_me2)}   = {py_me2 / py_me:6.2f} x the FMI 3.0 FMU's")
    print(f"    Python via plant.ode (CasADi VM)   {fmt(ca_ode)}   = {ca_ode / c_me:6.1f} x raw C")
    print(f"  CS step of {COMM_STEP * 1e3:g} ms (4 RK4 steps of 0.25 ms, 16 derivative evaluations)")
    print(f"    raw C (dlopen, fmi2DoStep)         {fmt(c_cs)}")
    print(f"    Python via fmpy (ctypes)           {fmt(py_cs)}   = {py_cs / c_cs:6.1f} x raw C")
    print(f"  ratios: CS 1 ms step / ME derivative (raw C) = {c_cs / c_me:.1f}; "
          f"real-time factor of the CS FMU alone: {COMM_STEP / c_cs:,.0f} (raw C), {COMM_STEP / py_cs:,.0f} (fmpy)")
    print("(figures only; times depend on the machine and its load)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
