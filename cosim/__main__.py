import sys

from .cli import main

try:
    sys.exit(main())
except KeyboardInterrupt:       # Ctrl-C: one line, not a traceback of wherever the run was (SIGTERM: 143)
    print("cosim: interrupted; the --out folder holds its earlier results (or, if the run was just being put in "
          "place, the new ones, complete)", file=sys.stderr)
    sys.exit(130)
