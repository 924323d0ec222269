"""`python -m benchmarks [name ...]`: run every benchmarks/bench_*.py module's main() in turn.

With names (e.g. `fmu planner`), only bench_<name>.py. Figures are printed,
never asserted; a benchmark that raises is reported and the others still run
(exit status 1 at the end if any failed).
"""
from __future__ import annotations

import importlib
import inspect
import sys
import time
import traceback
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).resolve().parent
    names = sorted(p.stem for p in here.glob("bench_*.py"))
    if any(a in ("-h", "--help") for a in argv):
        print(f"{__doc__.strip()}\n\nnames: {', '.join(n[len('bench_'):] for n in names)} (default: all)")
        return 0
    if argv:
        wanted = [a if a.startswith("bench_") else f"bench_{a}" for a in argv]
        unknown = [w for w in wanted if w not in names]
        if unknown:
            print(f"unknown benchmark(s) {unknown}; available: {', '.join(names)}", file=sys.stderr)
            return 2
        names = wanted
    failed = []
    for name in names:
        print(f"\n===== {name} =====", flush=True)
        start = time.perf_counter()
        try:
            module = importlib.import_module(f"benchmarks.{name}")
            entry = module.main
            # benchmarks with their own argparse get an empty argument list, not ours
            status = entry([]) if inspect.signature(entry).parameters else entry()
            if status not in (None, 0):
                failed.append(name)
        except Exception:
            traceback.print_exc()
            failed.append(name)
        print(f"----- {name}: {time.perf_counter() - start:.1f} s", flush=True)
    if failed:
        print(f"\nbenchmarks that failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
