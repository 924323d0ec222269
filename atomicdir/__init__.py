"""Result folders written atomically: a run's outputs appear all together or not at all.

`atomic_directory(target)` yields a fresh temporary sibling folder of `target` to write into. When the
block ends normally, the folder replaces `target` (an existing `target` is moved aside first and removed
only after the new one is in place); when the block raises (a failed or interrupted run), the temporary
folder is removed and `target`, with any earlier results, is untouched. Used by the planner
(planner/outputs.py) and the co-simulation (cosim/run.py).
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_directory(target: str | Path):
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
        old = None
        if target.exists():
            old = target.parent / f".{target.name}.old-{os.getpid()}-{time.time_ns()}"
            os.replace(target, old)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
