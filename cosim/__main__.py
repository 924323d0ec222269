"""`python -m cosim`: the co-simulation's command line (cosim/cli.py; `--help` lists its options)."""
import sys

from .cli import main

sys.exit(main())
