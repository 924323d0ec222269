"""Real-time factor of the 1 kHz closed loop per plant FMU and integrator, with the state error
against a tight-tolerance reference (`make bench`; prints figures, asserts nothing).

The reference is the same closed loop (same controller, Python blocks) on the CasADi plant
integrated by CVODES at rtol = atol = 1e-12 (cosim/reference_plant.py). Each variant runs the
nominal scenario of cosim/configs/default.toml on the plan in $COSIM_BENCH_PLAN or out/plan (or, if there is none,
on the synthetic stand-in plan of cosim/synthetic_plan.py); the state error is the largest
absolute difference of q, dq, delta, ddelta over all ticks. Real-time factor = simulated time /
wall time of the tick loop, best and median of several repetitions (the machine is shared).
"""
from __future__ import annotations

import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FMU_CS = ROOT / "fmus" / "LWR4PlusPitch_cs.fmu"
FMU_ME = ROOT / "fmus" / "LWR4PlusPitch_me.fmu"
CONFIG = ROOT / "cosim" / "configs" / "default.toml"
TARGET_RTF, TARGET_ERR = 100.0, 1e-6

# (label, fmu, integrator, substeps, loop, fmu_parameters, interface)
VARIANTS = [
    ("CS, FMU's RK4 h=0.25 ms (default)", FMU_CS, "fmu", None, "auto", {}, "auto"),
    ("CS, FMU's RK4 h=0.5 ms", FMU_CS, "fmu", None, "auto", {"rk4.h": 5e-4}, "auto"),
    ("CS, FMU's RK4 h=0.25 ms (default), Python blocks", FMU_CS, "fmu", None, "python", {}, "auto"),
    ("ME, master RK4 (C) 1 sub-step", FMU_ME, "rk4", 1, "auto", {}, "auto"),
    ("ME, master RK4 (C) 2 sub-steps", FMU_ME, "rk4", 2, "auto", {}, "auto"),
    ("ME, master RK4 (C) 3 sub-steps (default)", FMU_ME, "rk4", 3, "auto", {}, "auto"),
    ("ME, master RK4 (C) 4 sub-steps", FMU_ME, "rk4", 4, "auto", {}, "auto"),
    ("ME, master RK4 (C) 2 sub-steps, Python blocks", FMU_ME, "rk4", 2, "python", {}, "auto"),
    ("ME, master RK4 in Python 2 sub-steps", FMU_ME, "rk4-python", 2, "auto", {}, "auto"),
    ("ME, fmpy CVode rtol 1e-10", FMU_ME, "cvode", None, "auto", {}, "auto"),
    # the FMI 2.0 FMU's Model Exchange ([run] interface = "me"): the same equations as the FMI 3.0 ME FMU
    ("FMI 2.0 ME, master RK4 (C) 3 sub-steps", FMU_CS, "rk4", 3, "auto", {}, "me"),
]


def _plan_dir(tmp: Path) -> tuple[Path, str]:
    import os

    if os.environ.get("COSIM_BENCH_PLAN"):
        return Path(os.environ["COSIM_BENCH_PLAN"]), f"{os.environ['COSIM_BENCH_PLAN']} ($COSIM_BENCH_PLAN)"
    plan = ROOT / "out" / "plan"
    if (plan / "plan.json").is_file() and (plan / "trajectory.csv").is_file():
        return plan, "out/plan (planner)"
    from cosim.synthetic_plan import write_synthetic_plan

    return write_synthetic_plan(tmp / "plan"), "synthetic stand-in plan (no out/plan)"


def _state(result) -> np.ndarray:
    L = result.layout
    y = result.log.y
    return np.hstack([y[:, L["q"]], y[:, L["dq"]], y[:, L["motor_q"]], y[:, L["motor_dq"]]])


def main() -> int:
    from cosim.config import load_config
    from cosim.reference_plant import ReferencePlant
    from cosim.run import CosimSession

    missing = [p for p in (FMU_CS, FMU_ME) if not p.is_file()]
    if missing:
        print(f"bench_cosim: FMUs missing ({', '.join(map(str, missing))}); run `make fmu`")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        plan_dir, plan_label = _plan_dir(Path(tmp))
        cfg = load_config(CONFIG, scenario="nominal", integrator="fmu")
        cfg.progress = False
        session = CosimSession(cfg, plan_dir, FMU_CS)
        fmu_side = session.plant_side
        session.plant_side = ReferencePlant(session.plant, cfg.plant["inputs"], session.output_names, cfg.step, tol=1e-12)
        checked = session.plant_source
        # the reference run's metrics describe its own plant side, not the FMU the session checked
        session.plant_source = {**checked, "fmu": "none: the CasADi plant of the Modelica source, by CVODES"}
        ref = session.run()
        ref_state = _state(ref)
        session.plant_side, session.plant_source = fmu_side, checked
        session.close()
        sim_time = ref.log.ticks * cfg.step
        print(f"co-simulation benchmark: plan = {plan_label}, {ref.log.ticks} ticks of 1 ms ({sim_time:.3f} s simulated)")
        print(f"reference: CasADi plant + CVODES rtol = atol = 1e-12, landing {ref.metrics['cosim_distance_m']:.6f} m")
        print(f"target: real-time factor >= {TARGET_RTF:g} with state error <= {TARGET_ERR:g}\n")
        header = f"{'variant':<48} {'loop':<9} {'RTF best':>9} {'RTF med':>8} {'state err':>10} {'landing err':>11}  target"
        print(header)
        print("-" * len(header))
        rows = []
        for label, fmu, integ, sub, loop, fmu_params, interface in VARIANTS:
            c = load_config(CONFIG, scenario="nominal", integrator=integ, interface=interface)
            c.progress, c.loop = False, loop
            if sub:
                c.substeps = sub
            c.plant["fmu_parameters"] = dict(fmu_params)
            s = CosimSession(c, plan_dir, fmu)
            reps = 2 if integ in ("cvode", "rk4-python") or loop == "python" else 5
            rtf, res = [], None
            for _ in range(reps):
                res = s.run()
                rtf.append(res.metrics["realtime_factor"])
            err = float(np.max(np.abs(_state(res) - ref_state)))
            d_err = res.metrics["cosim_distance_m"] / ref.metrics["cosim_distance_m"] - 1.0
            ok = max(rtf) >= TARGET_RTF and err <= TARGET_ERR
            print(f"{label:<48} {s.loop_used:<9} {max(rtf):9.1f} {statistics.median(rtf):8.1f} {err:10.2e} "
                  f"{d_err:+11.2e}  {'yes' if ok else 'no'}")
            rows.append((label, max(rtf), err))
            s.close()
        best = max((r for r in rows if r[2] <= TARGET_ERR), key=lambda r: r[1], default=None)
        if best:
            print(f"\nfastest variant within the error bound: {best[0]}: {best[1]:.1f} x real time "
                  f"({best[1] / TARGET_RTF:.2f} x the target)")
        slow = [r for r in rows if "Python blocks" in r[0]]
        fast = {r[0]: r[1] for r in rows if "Python blocks" not in r[0]}
        for label, r, _ in slow:
            base = label.replace(", Python blocks", "")
            if base in fast:
                print(f"compiled controller tick vs Python blocks ({base}): {fast[base] / r:.1f} x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
