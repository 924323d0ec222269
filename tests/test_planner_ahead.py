"""planner/ahead.py: a function run in a forked child; its result, or None with the reason when the child
fails (an exception, a crash), so that the caller computes the value itself."""
import os
from pathlib import Path

import numpy as np
import pytest

from planner import ahead

pytestmark = pytest.mark.skipif(not ahead.available(), reason="no fork, one core, or a threaded test process")


def test_result_comes_back_from_the_child():
    parent = os.getpid()
    with ahead.Ahead(lambda: (os.getpid(), np.arange(3.0))) as job:
        pid, arr = job.result()
    assert pid != parent
    np.testing.assert_array_equal(arr, [0.0, 1.0, 2.0])


def _raise():
    raise ValueError("no screen")


def test_an_exception_in_the_child_gives_none_and_its_reason():
    job = ahead.Ahead(_raise)
    assert job.result() is None
    assert "ValueError" in job.error and "no screen" in job.error


def test_a_child_that_dies_gives_none():
    job = ahead.Ahead(lambda: os._exit(3))
    assert job.result() is None
    assert "no result" in job.error


def test_close_stops_a_child_whose_result_is_not_wanted():
    import time

    job = ahead.Ahead(lambda: time.sleep(60))
    t = time.perf_counter()
    job.close()
    job.close()                    # a second close does nothing
    assert time.perf_counter() - t < 10


def test_close_stops_a_busy_child_at_once_under_the_planners_sigterm_handler():
    """plan() forks within atomicdir.sigterm_as_interrupt; the child does not keep that handler, which would run
    only after the C call it is in (here a long SVD; in a plan, a NLP build or an IPOPT iteration)."""
    import time

    import numpy as np

    from atomicdir import sigterm_as_interrupt

    def busy():
        np.linalg.svd(np.random.default_rng(0).random((4000, 4000)))      # many seconds in LAPACK

    with sigterm_as_interrupt():
        job = ahead.Ahead(busy)
        time.sleep(0.5)                 # the child is in the SVD
        t = time.perf_counter()
        job.close()
    assert time.perf_counter() - t < 3.0        # a functional bound: the SVD alone takes far longer


def test_the_child_ends_when_its_parent_is_killed(tmp_path):
    """A planner killed while its child solves (SIGKILL: no cleanup runs) leaves no child behind."""
    import signal
    import subprocess
    import sys
    import time

    pidfile = tmp_path / "child.pid"
    script = (
        "import os, time\n"
        "from planner import ahead\n"
        f"job = ahead.Ahead(lambda: (open({str(pidfile)!r}, 'w').write(str(os.getpid())), time.sleep(60)))\n"
        "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1])
    try:
        for _ in range(200):
            if pidfile.exists() and pidfile.read_text():
                break
            time.sleep(0.05)
        child = int(pidfile.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        for _ in range(100):
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the child outlived its killed parent")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_refused_fork_leaves_the_plan_to_this_process(monkeypatch):
    """api.plan solves its first swings itself when no child process can be started (fork refused)."""
    import copy
    import tomllib

    from planner import k_search, plan
    from planner.api import clear_problem_caches

    if not ahead.available():   # now, not at collection: a thread another test left alive turns the child off
        pytest.skip("no child would be started here (ahead.available() is false): nothing to refuse")
    refused = []

    def refuse(*a, **k):
        refused.append(1)
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(k_search, "Ahead", refuse)
    with open(Path(__file__).resolve().parents[1] / "planner" / "configs" / "lwr4plus.toml", "rb") as f:
        cfg = tomllib.load(f)
    c = copy.deepcopy(cfg)
    c["release"].update(k=1.08375, k_min=1.08375)     # one k: a short plan
    clear_problem_caches()
    res = plan(c)
    assert refused == [1], "the plan did not try to start its child: the refused fork was not exercised"
    assert res.plan["solver"]["screens_ahead"] == {"solved": 0, "taken": 0}
    assert res.plan["distance"]["within_1_percent"]
