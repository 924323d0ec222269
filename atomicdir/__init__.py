"""Result folders written atomically: a run's outputs appear all together or not at all.

`atomic_directory(target, names)` yields a fresh temporary sibling folder of `target` to write into. When the
block ends normally, the folder replaces `target` (an existing `target` is moved aside first and removed
only after the new one is in place); when the block raises (a failed or interrupted run), the temporary
folder is removed and `target`, with any earlier results, is untouched. Used by the planner
(planner/outputs.py) and the co-simulation (cosim/run.py).

Only a folder of earlier results is replaced: `names` are the files a run writes, and a `target` that is a
file, or a folder holding anything else (`--out .` or `--out ~` by mistake), is refused with
`NotAResultFolder` before anything is written or removed. `check_replaceable(target, names)` is the same
check, for a command line to call before its run instead of after it. `with sigterm_as_interrupt():` makes a
`kill` clean up as Ctrl-C does, and `raise_pending_interrupt()` raises again an interrupt that a library caught.
What a SIGKILL leaves (no handler runs then: the hidden `.<name>.tmp-<host>-<pid>-*` folder of partial results) is
removed by the next run into the same folder (`_remove_stale_siblings`).
"""
from __future__ import annotations

import glob
import os
import re
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path


class NotAResultFolder(ValueError):
    """The output path exists and is not a folder of this tool's results: replacing it would delete data."""


def check_replaceable(target: str | Path, names) -> None:
    """Raise NotAResultFolder unless `target` is absent, or a folder holding only entries among `names`, and
    its results can be written there (see `_check_writable`)."""
    target = _absolute(target)
    if Path.cwd().resolve().is_relative_to(target):
        # `--out .` (or ""): the folder would be replaced under the caller's feet, and its temporary sibling
        # would be made inside it (Path(".").parent is ".")
        raise NotAResultFolder(f"output folder {target} is the current folder or holds it: give a folder "
                               "below it")
    if not target.exists() and not target.is_symlink():
        _check_writable(target)
        return
    if target.is_symlink() or not target.is_dir():
        raise NotAResultFolder(
            f"output folder {target} exists and is not a folder (a file or a link): refusing to replace it; "
            "choose a new or empty folder, or one that holds earlier results of the same command")
    ours = set(names)
    foreign = sorted(e.name for e in target.iterdir() if e.name not in ours)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise NotAResultFolder(
            f"output folder {target} holds entries that this command does not write ({shown}): refusing to "
            f"replace it, which would delete them; choose a new or empty folder, or one that holds only "
            f"earlier results ({', '.join(sorted(names))})")
    _check_writable(target)


def _absolute(target: str | Path) -> Path:
    """`target` as an absolute path with `..` and linked parent folders resolved, its last part kept as it is (a
    link there is refused, not followed). Path.absolute() keeps `..`: `--out runs/nominal/../nominal` passed the
    checks as another folder than runs/nominal, and the swap then lost it."""
    path = Path(os.path.normpath(Path(target).absolute()))
    return path.parent.resolve() / path.name if path.name else path


def _check_writable(target: Path) -> None:
    """Raise NotAResultFolder unless a folder can be made beside `target` (where atomic_directory writes): its
    nearest existing ancestor must be a folder in which a probe folder can be created. Tried, not judged from
    the permission bits, which do not show a read-only mount, /proc or an immutable folder (and root passes
    os.access); the probe is removed, and no missing parent is created before the run."""
    ancestor = target.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise NotAResultFolder(f"output folder {target} cannot be made: {ancestor} is a file, not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=f".{target.name}.probe-", dir=ancestor))
    except OSError as e:
        raise NotAResultFolder(f"output folder {target} cannot be written: no folder can be made in {ancestor} "
                               f"({e.strerror or e}); choose a folder you can write to") from None


_pending = None     # the signal number of an interrupt within sigterm_as_interrupt(), until its block ends


@contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM (`kill`, a job scheduler's stop) ends the process as Ctrl-C does, by an
    exception (SystemExit 143 = 128 + 15), so that `atomic_directory` removes its temporary folder (Python's
    default action ends the process at once and leaves it behind). The previous handler is restored after
    the block; outside the main thread, where no handler can be set, the block runs unchanged.

    Both signals (SIGINT only where Python's default handler has it) are also recorded, for
    `raise_pending_interrupt`: a C library that checks for signals during a long call may catch the
    exception and return as if the call had failed. CasADi does so inside IPOPT's iterations (the solve
    returns NonIpopt_Exception_Thrown), and a planner that then went on to its next guess finished the plan
    and exited 0 after a `kill`."""
    import signal
    import threading

    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _stop(signum, frame):
        global _pending
        _pending = signum
        raise _interrupt(signum)

    signals = [signal.SIGTERM]
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:      # not one that a caller set
        signals.append(signal.SIGINT)
    previous = {s: signal.signal(s, _stop) for s in signals}
    outer = _pending
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _pending = outer


def _interrupt(signum: int) -> BaseException:
    import signal

    return KeyboardInterrupt() if signum == signal.SIGINT else SystemExit(128 + signum)


def interruption(exc: BaseException, out: str | Path, what: str) -> tuple[int, str]:
    """A CLI's exit code and one-line note for an interrupt that ended it within `sigterm_as_interrupt()`:
    KeyboardInterrupt (Ctrl-C, 130) or its SystemExit 143 (SIGTERM), with what `out`, the --out folder of the
    `what` ('plan', 'run') being put in place atomically, holds now. Raises `exc` again for another SystemExit
    (argparse's --help, a usage error)."""
    code = 130 if isinstance(exc, KeyboardInterrupt) else getattr(exc, "code", None)
    if code not in (130, 143):
        raise exc
    out = Path(out)
    held = (f"{out} holds its earlier results (or, if the {what} was just being put in place, the new ones, "
            "complete)" if out.exists() else f"nothing was written to {out}")
    return code, f"{'interrupted' if code == 130 else 'terminated'}; {held}"


def raise_pending_interrupt() -> None:
    """Raise again the interrupt (KeyboardInterrupt, or SystemExit 128 + signal) that arrived within
    `sigterm_as_interrupt()`, if one did: for a caller of a library that may have caught it (see there)."""
    if _pending is not None:
        raise _interrupt(_pending)


@contextmanager
def atomic_directory(target: str | Path, names):
    target = _absolute(target)
    check_replaceable(target, names)
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_siblings(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-{_HOST}-{os.getpid()}-", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())      # mkdtemp makes it 0700: results are for other users to read too
    old, swapped = None, False
    try:
        yield tmp
        if target.exists():
            check_replaceable(target, names)    # again: it may have changed while the block ran
            old = target.parent / f".{target.name}.old-{_HOST}-{os.getpid()}-{time.time_ns()}"
        with _signals_deferred():
            _swap(target, tmp, old)
            swapped = True
    except BaseException:
        # an interrupt deferred during the swap is raised as the swap ends: the new results are then in place
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if swapped and old is not None:     # only once the new results are in place: else `old` may be all there is
            _remove_tree(old)


_HOST = re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"
STALE_S = 86400.0       # a temporary sibling this old is stale whoever made it (another host's, an older name)


def _remove_stale_siblings(target: Path) -> None:
    """Remove the temporary folders of earlier runs into `target` that were killed (SIGKILL, a power cut) before
    they could clean up: `.<name>.tmp-<host>-<pid>-*` (new results being written) and `.<name>.old-<host>-<pid>-*`
    (earlier results moved aside) of a process of this host that is gone, or older than STALE_S (another host's,
    an older name); an `.old-` one only where `target` exists, since a kill between the two renames of `_swap`
    leaves the earlier results there alone. Why: a killed run left its partial results in a hidden folder beside
    the new ones for good."""
    now = time.time()
    for kind in ("tmp", "old"):
        named = re.compile(rf"\.{re.escape(target.name)}\.{kind}-(?P<host>[A-Za-z0-9._]+)-(?P<pid>\d+)-[^-]+")
        for sib in target.parent.glob(f".{glob.escape(target.name)}.{kind}-*"):
            try:
                age = now - sib.lstat().st_mtime
            except OSError:
                continue
            m = named.fullmatch(sib.name)
            gone = m is not None and m["host"] == _HOST and not _alive(int(m["pid"]))
            if (gone or age > STALE_S) and (kind == "tmp" or target.exists()):
                _remove_tree(sib)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:     # another user's process
        return True
    return True


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _remove_tree(path: Path) -> None:
    """Remove the earlier results moved aside, also where their folder was made read-only (a user's chmod):
    rmtree alone failed there and left the hidden `.old-` folder behind, in silence."""
    def writable_again(func, failed, exc_info):
        if isinstance(exc_info[1], PermissionError):
            os.chmod(os.path.dirname(failed), 0o700)
            try:
                func(failed)
            except OSError:
                pass

    shutil.rmtree(path, onerror=writable_again)


def _swap(target: Path, tmp: Path, old: Path | None) -> None:
    """`tmp` becomes `target`; an existing `target` is moved to `old` first and moved back if the second
    rename fails, so that `target` is never left missing."""
    if old is not None:
        os.replace(target, old)
    try:
        os.replace(tmp, target)
    except BaseException as exc:
        if old is not None:
            try:
                os.replace(old, target)
            except OSError:
                raise OSError(f"{target}: the new results could not be moved in ({exc}), nor the earlier ones back: "
                              f"they are in {old}") from exc
        raise


@contextmanager
def _signals_deferred():
    """SIGINT and SIGTERM recorded, not acted on, within the block, then passed to the handlers they had (so a
    Ctrl-C or `kill` between the two renames of `_swap` acts after them: `target` missing, with the earlier results
    only in a hidden `.old-` folder, or both removed, was the other outcome). Python runs its signal handlers in
    the main thread whichever thread the signal reached, so a handler defers them all; a signal mask of the main
    thread did not, once a library (OpenBLAS) had started threads. A signal that is ignored stays ignored."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler not in (signal.SIG_IGN, None):       # None: a handler not set from Python, left alone
            previous[sig] = signal.signal(sig, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in got:
            signal.raise_signal(sig)
