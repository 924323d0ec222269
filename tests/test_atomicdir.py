"""atomicdir.atomic_directory: a result folder appears complete or not at all."""
import pytest

from atomicdir import atomic_directory


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir())


def test_success_replaces_the_folder_and_leaves_nothing_behind(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_directory(target) as tmp:
        (tmp / "new.txt").write_text("new")
        assert (target / "old.txt").exists()          # nothing visible until the block ends
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert _siblings(target) == ["out"]


def test_failure_keeps_the_earlier_results(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "plan.json").write_text("earlier")
    with pytest.raises(KeyboardInterrupt):
        with atomic_directory(target) as tmp:
            (tmp / "plan.json").write_text("half")
            raise KeyboardInterrupt                  # an interrupted run
    assert (target / "plan.json").read_text() == "earlier"
    assert _siblings(target) == ["out"]


def test_first_run_creates_parents(tmp_path):
    target = tmp_path / "a" / "b" / "out"
    with atomic_directory(target) as tmp:
        (tmp / "x").write_text("1")
    assert (target / "x").read_text() == "1" and _siblings(target) == ["out"]
