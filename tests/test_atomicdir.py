"""atomicdir.atomic_directory: a result folder appears complete or not at all."""
import os
import signal
import time
from pathlib import Path

import pytest

from atomicdir import NotAResultFolder, atomic_directory, check_replaceable

NAMES = ("plan.json", "new.txt", "x")


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir())


def test_success_replaces_the_folder_and_leaves_nothing_behind(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("old")
    with atomic_directory(target, NAMES) as tmp:
        (tmp / "new.txt").write_text("new")
        assert (target / "plan.json").exists()        # nothing visible until the block ends
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert _siblings(target) == ["out"]


def test_failure_keeps_the_earlier_results(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    with pytest.raises(KeyboardInterrupt):
        with atomic_directory(target, NAMES) as tmp:
            (tmp / "plan.json").write_text("half")
            raise KeyboardInterrupt                  # an interrupted run
    assert (target / "plan.json").read_text() == "earlier"
    assert _siblings(target) == ["out"]


def test_first_run_creates_parents(tmp_path):
    target = tmp_path / "a" / "b" / "out"
    with atomic_directory(target, NAMES) as tmp:
        (tmp / "x").write_text("1")
    assert (target / "x").read_text() == "1" and _siblings(target) == ["out"]


@pytest.mark.parametrize("kind", ["file", "foreign folder", "link"])
def test_a_path_that_is_not_a_result_folder_is_refused_untouched(tmp_path, kind):
    # `--out .` or `--out ~` by mistake must not move a user's folder aside and delete it
    target = tmp_path / "out"
    if kind == "file":
        target.write_text("data")
    elif kind == "foreign folder":
        target.mkdir()
        (target / "plan.json").write_text("earlier")
        (target / "thesis.tex").write_text("mine")
    else:
        (tmp_path / "elsewhere").mkdir()
        target.symlink_to(tmp_path / "elsewhere")
    ran = []
    with pytest.raises(NotAResultFolder, match="thesis.tex" if kind == "foreign folder" else "is not a folder"):
        with atomic_directory(target, NAMES) as tmp:
            ran.append(tmp)
    assert not ran                                  # refused before the block, nothing written
    if kind == "file":
        assert target.read_text() == "data"
    elif kind == "foreign folder":
        assert (target / "thesis.tex").read_text() == "mine" and (target / "plan.json").read_text() == "earlier"
    assert _siblings(target) == (["elsewhere", "out"] if kind == "link" else ["out"])


def test_sigterm_while_writing_leaves_the_earlier_results_and_no_temporary_folder(tmp_path):
    # `kill` during the write: by default Python ends at once and the temporary folder stays behind
    import subprocess
    import sys
    from pathlib import Path

    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    script = (
        "import os, signal, time\n"
        "from atomicdir import atomic_directory, sigterm_as_interrupt\n"
        "with sigterm_as_interrupt():\n"
        f"    with atomic_directory({str(target)!r}, ['plan.json']) as tmp:\n"
        "        (tmp / 'plan.json').write_text('half')\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(30)\n")
    r = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert r.returncode == 143
    assert (target / "plan.json").read_text() == "earlier"
    assert _siblings(target) == ["out"]


def test_an_out_below_a_file_is_refused_before_the_block(tmp_path):
    (tmp_path / "afile").write_text("data")
    ran = []
    with pytest.raises(NotAResultFolder, match="is a file, not a folder"):
        with atomic_directory(tmp_path / "afile" / "sub" / "out", NAMES) as tmp:
            ran.append(tmp)
    assert not ran and (tmp_path / "afile").read_text() == "data"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, where no folder can be made")
def test_an_out_where_nothing_can_be_written_is_refused_by_check_replaceable(tmp_path):
    # the permission bits do not show it (root may write everywhere they allow): the folder is tried
    with pytest.raises(NotAResultFolder, match="cannot be written: no folder can be made in /proc"):
        check_replaceable("/proc/longest-pitch-out", NAMES)
    check_replaceable(tmp_path / "new" / "out", NAMES)        # a writable place with parents still to make
    assert _siblings(tmp_path / "x") == []                     # the probe is gone, no parent was made


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("other_thread", [False, True])
def test_an_interrupt_during_the_swap_waits_until_the_new_results_are_in_place(tmp_path, monkeypatch, signame,
                                                                               other_thread):
    # between moving the earlier results aside and moving the new ones in, `out` would be missing (or, with the
    # interrupt raised there, both removed). With another thread alive (OpenBLAS starts some), the kernel gives a
    # process signal to a thread that does not block it: a signal mask of the main thread did not defer it
    import threading
    import time

    from atomicdir import sigterm_as_interrupt

    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    real_replace = os.replace
    calls = []
    sig = getattr(signal, signame)

    def replace_then_interrupt(src, dst):
        real_replace(src, dst)
        calls.append(dst)
        if len(calls) == 1:              # Ctrl-C or kill right after the earlier results moved aside
            if thread:
                # to the other thread, as the kernel may give it; its handler's flag is seen by the main thread
                # within the sleep's return
                signal.pthread_kill(thread.ident, sig)
                time.sleep(0.05)
            else:
                os.kill(os.getpid(), sig)

    stop = threading.Event()
    thread = threading.Thread(target=stop.wait) if other_thread else None
    monkeypatch.setattr(os, "replace", replace_then_interrupt)
    # Python's own SIGINT handler, whatever this process inherited (a job started in the background of a
    # non-interactive shell, a CI runner, has SIGINT ignored); SIGTERM as the CLIs have it
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        if thread:
            thread.start()
        with pytest.raises(KeyboardInterrupt if sig == signal.SIGINT else SystemExit) as stopped:
            with sigterm_as_interrupt(), atomic_directory(target, NAMES) as tmp:
                (tmp / "plan.json").write_text("new")
        if sig == signal.SIGTERM:
            assert stopped.value.code == 143        # 128 + 15, as a process killed by SIGTERM reports
    finally:
        signal.signal(signal.SIGINT, previous)
        stop.set()
        if thread:
            thread.join()
    assert len(calls) == 2 and (target / "plan.json").read_text() == "new"
    assert _siblings(target) == ["out"]


def test_an_out_with_dot_dot_is_the_folder_it_names(tmp_path, monkeypatch):
    # Path.absolute() keeps "..": runs/nominal/../nominal passed as another folder, and the swap lost it
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    with atomic_directory(tmp_path / "out" / ".." / "out", NAMES) as tmp:
        (tmp / "plan.json").write_text("new")
    assert (target / "plan.json").read_text() == "new" and _siblings(target) == ["out"]
    monkeypatch.chdir(target)
    with pytest.raises(NotAResultFolder, match="is the current folder or holds it"):
        check_replaceable("../out", NAMES)


def test_a_failed_move_of_the_new_results_puts_the_earlier_ones_back(tmp_path, monkeypatch):
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    real_replace = os.replace

    def second_fails(src, dst):
        if Path(src).name.startswith(".out.tmp-"):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", second_fails)
    with pytest.raises(OSError, match="No space"):
        with atomic_directory(target, NAMES) as tmp:
            (tmp / "plan.json").write_text("new")
    assert (target / "plan.json").read_text() == "earlier" and _siblings(target) == ["out"]


def test_the_current_folder_is_refused_as_an_out(tmp_path, monkeypatch):
    # `--out .` in an empty folder passed the check, then the run's own temporary folder (made inside it, as
    # Path(".").parent is ".") made it foreign after the whole run
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    for out in (".", "", str(tmp_path)):
        with pytest.raises(NotAResultFolder, match="is the current folder or holds it"):
            check_replaceable(out, NAMES)
    with atomic_directory("sub", NAMES) as tmp:          # a relative folder below it is fine
        (tmp / "x").write_text("1")
    assert (work / "sub" / "x").read_text() == "1" and sorted(p.name for p in work.iterdir()) == ["sub"]


def test_the_results_folder_has_the_umask_mode_not_mkdtemps_0700(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_directory(tmp_path / "out", NAMES) as tmp:
            (tmp / "x").write_text("1")
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o755


def test_earlier_results_in_a_read_only_folder_are_removed_after_the_swap(tmp_path, monkeypatch):
    # as a user without root's override: an unlink in a folder without its write bit fails (root's passes,
    # hence the stand-in), and rmtree(ignore_errors=True) left the hidden .old- folder behind
    import stat

    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    target.chmod(0o555)
    real_unlink = os.unlink

    def unlink_as_a_user(path, *, dir_fd=None):
        parent = os.stat(dir_fd) if dir_fd is not None else os.stat(os.path.dirname(path))
        if not parent.st_mode & stat.S_IWUSR:
            raise PermissionError(13, "Permission denied", path)
        return real_unlink(path, dir_fd=dir_fd)

    monkeypatch.setattr(os, "unlink", unlink_as_a_user)
    with atomic_directory(target, NAMES) as tmp:
        (tmp / "plan.json").write_text("new")
    assert (target / "plan.json").read_text() == "new" and _siblings(target) == ["out"]


def test_when_neither_rename_succeeds_the_earlier_results_are_kept_where_the_error_says(tmp_path, monkeypatch):
    """The new results could not be moved in and the earlier ones not back: they are the only copy, in the `.old-`
    folder the error names; the clean-up must not remove it (it did so only once the swap succeeded, untested)."""
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    real_replace = os.replace

    def only_the_first_works(src, dst):
        if Path(src) == target:
            return real_replace(src, dst)        # the earlier results moved aside
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", only_the_first_works)
    with pytest.raises(OSError, match=r"nor the earlier ones back: they are in (\S+)") as caught:
        with atomic_directory(target, NAMES) as tmp:
            (tmp / "plan.json").write_text("new")
    kept = Path(str(caught.value).rsplit("they are in ", 1)[1])
    assert kept.name.startswith(".out.old-") and (kept / "plan.json").read_text() == "earlier"


def test_a_target_that_became_foreign_while_the_block_ran_is_not_replaced(tmp_path):
    """The folder is checked again when the block ends: a file that another program put there meanwhile would
    have been deleted with the earlier results."""
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    with pytest.raises(NotAResultFolder, match="holds entries that this command does not write"):
        with atomic_directory(target, NAMES) as tmp:
            (tmp / "plan.json").write_text("new")
            (target / "notes.txt").write_text("a user's file, written during the run")
    assert (target / "notes.txt").is_file() and (target / "plan.json").read_text() == "earlier"
    assert _siblings(target) == ["out"]


def test_the_temporary_folders_of_a_killed_run_are_removed_by_the_next(tmp_path):
    """A run killed by SIGKILL (no handler runs) left its partial results in `.out.tmp-*`, and the earlier ones
    moved aside in `.out.old-*`, for good; the next run into `out` removes those of a process of this host that is
    gone, or older than a day, and never an `.old-` folder while `out` is missing (then it holds the earlier
    results alone), nor one of a live process (a run into the same folder at the same time)."""
    import subprocess
    import sys

    import atomicdir

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    host = atomicdir._HOST
    stale = [f".out.tmp-{host}-{gone}-abcd1234", f".out.old-{host}-{gone}-1", ".out.tmp-k3j2h1g0"]
    live = [f".out.tmp-{host}-{os.getpid()}-live0000", f".out.tmp-otherhost-{gone}-abcd1234"]
    for name in stale + live:
        (tmp_path / name).mkdir()
        (tmp_path / name / "plan.json").write_text("partial")
    day_old = time.time() - atomicdir.STALE_S - 60
    os.utime(tmp_path / ".out.tmp-k3j2h1g0", (day_old, day_old))      # a name without host and pid: by its age
    # `out` missing: the `.old-` folder of the dead run is what holds the earlier results, kept
    with atomic_directory(tmp_path / "out", NAMES) as tmp:
        (tmp / "plan.json").write_text("new")
    assert _siblings(tmp_path / "out") == sorted(["out", f".out.old-{host}-{gone}-1"] + live)
    with atomic_directory(tmp_path / "out", NAMES) as tmp:
        (tmp / "plan.json").write_text("newer")
    assert _siblings(tmp_path / "out") == sorted(["out"] + live)
    assert (tmp_path / "out" / "plan.json").read_text() == "newer"
