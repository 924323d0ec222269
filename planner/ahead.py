"""Run one function ahead, in a forked child process, while the caller goes on (the k iteration's first
swings, k_search.py).

CasADi's objects are not thread-safe (their reference counts are not atomic), so a second core can only be used
by a second process. A forked child starts with a copy of the caller's memory (the plant, the built NLPs) and
needs no pickling of CasADi objects; it sends back only the function's result (plain data, pickled through a
pipe). The caller must treat that result as a prediction: k_search._SwingsAhead checks that a child's swing
was solved from the same release state and seeds, and as the same kind of solve, as its own before taking it.

The child ends with its parent: a planner killed (SIGKILL, SIGTERM) while its child solves leaves no process
behind (Linux's parent-death signal, `_die_with_parent`).

Inputs: a function of no arguments. Output (`Ahead.result`): its return value, or None if the child failed
(an exception, a crash, a result that does not pickle); the caller then computes the value itself.
"""
from __future__ import annotations

import multiprocessing
import os
import sys
import threading


def available() -> bool:
    """True where a child can be forked safely and run beside the caller: Linux, fork, more than one core that
    this process may run on, and a caller with a single Python thread (forking a threaded process can leave the
    child with a lock held)."""
    return (sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()
            and len(os.sched_getaffinity(0)) > 1 and threading.active_count() == 1)


def _die_with_parent(parent: int) -> None:
    """Ask Linux to end this child when its parent dies (prctl PR_SET_PDEATHSIG): a planner killed by SIGKILL
    or SIGTERM would otherwise leave the child solving its swings to the end, for nobody."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):   # no prctl: the child ends when it has sent, as before
        return
    if os.getppid() != parent:          # the parent died before the request was in place
        os._exit(0)


def _child(fn, conn, parent):
    import signal

    # `close()` stops the child with SIGTERM, at once: it has nothing to clean up. The handler inherited from the
    # parent (atomicdir.sigterm_as_interrupt) would wait for the next Python bytecode or IPOPT iteration
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent(parent)
    try:
        value = fn()
        conn.send((True, value))
    except BaseException as e:      # noqa: BLE001 - reported to the caller, who computes the value itself
        try:
            conn.send((False, repr(e)))
        except Exception:           # noqa: BLE001
            pass
    finally:
        conn.close()


class Ahead:
    """`fn()` started in a forked child (see module doc). `result()` waits for it; `close()` stops it if its
    result is no longer wanted (the caller failed before asking). Use as a context manager."""

    def __init__(self, fn):
        ctx = multiprocessing.get_context("fork")
        self._recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_child, args=(fn, send, os.getpid()), daemon=True)
        self._proc.start()
        send.close()
        self.error = None           # why result() is None, if it is

    def result(self):
        """The child's return value, or None (and `error` says why) if it failed."""
        try:
            ok, value = self._recv.recv()
        except (EOFError, OSError) as e:
            self.error = f"no result from the child process ({type(e).__name__})"
            return None
        finally:
            self._proc.join(timeout=5.0)    # it exits once it has sent
            self.close()
        if not ok:
            self.error = value
            return None
        return value

    def close(self):
        """Stop the child (if it still runs) and release the pipe; safe to call more than once."""
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join()
        if not self._recv.closed:
            self._recv.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
