"""Command line: `python -m export --model LWRPitch.LWR4PlusPitch --out fmus`.

Builds <out>/<Model>_me.fmu (FMI 3.0 Model Exchange) and <out>/<Model>_cs.fmu
(FMI 2.0 Co-Simulation and Model Exchange); `--check FILE...` only checks existing FMUs.
Exit status: 0 success; 2 bad input: a Modelica source error (message names file and line), an --out or
--modelica-dir that cannot be used (refused before any build work), an FMU given to --check that is not
readable or not standard (each FMU's problems are listed); 1 export failure (a built FMU failing its checks,
gcc); 130 Ctrl-C, 143 SIGTERM (the build's temporary files removed; within the ME FMU's compile, which is
CasADi's and runs through system(), which ignores SIGINT, only a SIGTERM ends it, after that compile). Errors are
printed as one paragraph, no traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model import MODELICA_DIR, ModelicaError
from model.modelica_import import library_model_note

from .build import KINDS, build_fmus
from .errors import ExportError, InputError
from .verify import check_fmu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="LWRPitch.LWR4PlusPitch", help="Modelica model (package.Model)")
    ap.add_argument("--out", type=Path, default=Path("fmus"), help="output directory for the .fmu files")
    ap.add_argument("--modelica-dir", type=Path, default=MODELICA_DIR, help="directory holding the Modelica package")
    ap.add_argument("--kinds", default=",".join(KINDS), help="which FMUs: me, cs or me,cs")
    ap.add_argument("--check", nargs="+", type=Path, metavar="FMU", help="only check these FMUs for standardness")
    args = ap.parse_args(argv)
    from atomicdir import sigterm_as_interrupt

    # a `kill` (SIGTERM) ends the export as Ctrl-C does, by an exception: the build's temporary folder, its
    # compiler and an --out folder it made are removed (the process had ended at once, leaving them)
    existed = args.out.exists()
    with sigterm_as_interrupt():
        try:
            return _main(ap, args)
        except (KeyboardInterrupt, SystemExit) as exc:
            code = 130 if isinstance(exc, KeyboardInterrupt) else exc.code
            if code not in (130, 143):      # a SystemExit of argparse's (--help, a usage error): as it is
                raise
            held = ("nothing was written" if not existed or not args.out.exists() else
                    f"{args.out} holds the FMUs it held before (none of this build's were put there, or all were)")
            print(f"export: interrupted{'' if args.check else f'; {held}'}", file=sys.stderr)
            return code


def _main(ap, args) -> int:
    try:
        if args.check:
            bad = 0
            for path in args.check:
                try:
                    problems = check_fmu(path)
                except ExportError as exc:  # not even readable: say so and go on with the next FMU
                    print(f"error: {exc}", file=sys.stderr)
                    bad += 1
                    continue
                print(f"{path}: {'ok' if not problems else f'{len(problems)} problem(s)'}")
                for p in problems:
                    print(f"  - {p}")
                bad += bool(problems)
            return 2 if bad else 0
        kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
        unknown = [k for k in kinds if k not in KINDS]
        if unknown or not kinds:
            ap.error(f"--kinds: unknown kind(s) {unknown}; choose from {', '.join(KINDS)}")
        note = library_model_note(args.model, args.modelica_dir)
        if note:
            print(f"warning: {note}", file=sys.stderr)
        for kind, path in build_fmus(args.model, args.out, args.modelica_dir, kinds).items():
            print(f"wrote {path} ({'FMI 3.0 Model Exchange' if kind == 'me' else 'FMI 2.0 Co-Simulation and Model Exchange'})")
        return 0
    except (ModelicaError, InputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
