"""planner/ahead.py: a function run in a forked child; its result, or None with the reason when the child
fails (an exception, a crash), so that the caller computes the value itself."""
import os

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
