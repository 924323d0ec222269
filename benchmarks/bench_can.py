"""Real-time factor of the co-simulation over the CAN transports next to direct calls (`make bench`).

Runs the nominal scenario of cosim/configs/default.toml (CS FMU, plan in out/plan or the
synthetic stand-in plan) through the master (cosim/run.py) with:
  - direct calls, compiled-tick loop (the default, fastest path),
  - direct calls, Python loop (the loop every bus transport uses: the like-for-like baseline),
  - the python-can virtual bus (cosim/can_bus.CanTransport), without and with a BLF log,
  - the virtual bus with injected faults (1 % drop, delay, corruption each).
Real-time factor = simulated time / wall time of the tick loop, best and median of a few
repetitions (the machine is shared). Then the per-tick cost of the bus alone, split into the
DBC codec (cantools encode/decode + CRC) and python-can's virtual bus (send/recv), without a plant.
Prints figures; asserts nothing.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FMU_CS = ROOT / "fmus" / "LWR4PlusPitch_cs.fmu"
CONFIG = ROOT / "cosim" / "configs" / "default.toml"
REPEATS = 3
FAULTS = dict(drop_rate=0.01, delay_rate=0.01, delay_ticks=2, corrupt_rate=0.01, seed=1)


def _plan_dir(tmp: Path) -> tuple[Path, str]:
    plan = ROOT / "out" / "plan"
    if (plan / "plan.json").is_file() and (plan / "trajectory.csv").is_file():
        return plan, "out/plan (planner)"
    from cosim.synthetic_plan import write_synthetic_plan

    return write_synthetic_plan(tmp / "plan"), "synthetic stand-in plan (no out/plan)"


def _bus_only_cost(n_joints: int, ticks: int = 2000) -> tuple[float, float]:
    """(codec us/tick, codec + virtual bus us/tick) for one status + one command exchange."""
    from cosim.can_bus import CanTransport
    from cosim.can_codec import JointFrameCodec
    from cosim.transport import JointCommand, JointStatus

    z = np.linspace(0.1, 0.3, n_joints)
    st = JointStatus(0, z, z, z)
    cmd = JointCommand(0, z, np.full(n_joints, 2000.0), np.full(n_joints, 0.7), z)
    codec = JointFrameCodec(n_joints)
    t0 = time.perf_counter()
    for k in range(ticks):
        for f in codec.encode_status(st, k, 0.0):
            codec.decode_status_frame(f)
        for f in codec.encode_command(cmd, k, 0.0):
            codec.decode_command_frame(f)
    codec_us = (time.perf_counter() - t0) / ticks * 1e6
    tr = CanTransport(n_joints)
    t0 = time.perf_counter()
    for k in range(ticks):
        tr.exchange_status(k, k * 1e-3, st)
        tr.exchange_command(k, k * 1e-3, cmd)
    total_us = (time.perf_counter() - t0) / ticks * 1e6
    tr.close()
    return codec_us, total_us


def main() -> int:
    from cosim.can_bus import CanTransport
    from cosim.config import load_config
    from cosim.run import CosimSession
    from cosim.transport import DirectTransport

    if not FMU_CS.is_file():
        print(f"bench_can: {FMU_CS} missing; run `make fmu`")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plan_dir, plan_label = _plan_dir(tmp)
        cfg = load_config(CONFIG, scenario="nominal", integrator="fmu")
        cfg.progress = False
        session = CosimSession(cfg, plan_dir, FMU_CS)
        n = session.n
        variants = [
            ("direct calls, compiled-tick loop", "auto", lambda: DirectTransport()),
            ("direct calls, Python loop", "python", lambda: DirectTransport()),
            ("virtual bus", "python", lambda: CanTransport(n)),
            ("virtual bus + BLF log", "python", lambda: CanTransport(n, log_path=tmp / "can.blf")),
            ("virtual bus + ASC log", "python", lambda: CanTransport(n, log_path=tmp / "can.asc")),
            ("virtual bus, 1 % drop/delay/corrupt", "python", lambda: CanTransport(n, faults=FAULTS)),
        ]
        print(f"CAN transport benchmark: plan = {plan_label}, {session.n_ticks()} ticks of 1 ms, CS FMU, {n} joints")
        print(f"{'transport':<38} {'loop':<9} {'RTF best':>9} {'RTF med':>8} {'vs direct/Python':>17} {'landing [m]':>13}")
        base = None
        try:
            for label, loop, make in variants:
                rtfs, dist, used = [], None, None
                for _ in range(REPEATS):
                    session.config.loop = loop
                    session.make_transport = lambda n_ticks, make=make: make()
                    result = session.run()
                    rtfs.append(result.metrics["realtime_factor"])
                    dist, used = result.metrics["cosim_distance_m"], session.loop_used
                del session.make_transport
                best, med = max(rtfs), statistics.median(rtfs)
                if label == "direct calls, Python loop":
                    base = best
                ratio = f"{best / base:.2f}" if base else "-"
                print(f"{label:<38} {used:<9} {best:9.1f} {med:8.1f} {ratio:>17} {dist:13.9f}")
        finally:
            session.close()
    codec_us, total_us = _bus_only_cost(n)
    print(f"\nbus cost per 1 ms tick without a plant ({n} joints, one status + one command exchange):")
    print(f"  DBC codec (cantools + E2E CRC)  {codec_us:7.1f} us")
    print(f"  codec + python-can virtual bus  {total_us:7.1f} us  -> the bus alone caps the loop at "
          f"{1e3 / total_us:.1f} x real time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
