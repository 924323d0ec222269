"""The on-disk plant cache (model/plant_cache.py): a cached plant is the translated plant, a changed source
or a broken entry is translated anew, a Modelica error caches nothing."""
import shutil

import casadi as ca
import numpy as np
import pytest

from model import MODELICA_DIR, ModelicaError
from model.plant import translate_plant
from model.plant_cache import cached_plant

MODEL = "LWRPitch.LWR4PlusPitch"


class Counting:
    """translate_plant, counting its calls (a cache hit does not call it)."""

    def __init__(self):
        self.calls = 0

    def __call__(self, name, modelica_dir):
        self.calls += 1
        return translate_plant(name, modelica_dir)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("PLANT_CACHE", str(d))
    return d


def _entries(d):
    return sorted(p for p in d.glob("*.json")) if d.exists() else []


def _c_code(f):
    cg = ca.CodeGenerator("f.c")
    cg.add(f)
    return cg.dump()


def test_cached_plant_is_the_translated_plant(cache):
    translate = Counting()
    fresh = cached_plant(MODEL, MODELICA_DIR, translate)
    assert translate.calls == 1 and len(_entries(cache)) == 1
    hit = cached_plant(MODEL, MODELICA_DIR, translate)
    assert translate.calls == 1, "the second load must come from the cache"
    assert hit is not fresh
    for attr in ("name", "states", "inputs", "outputs", "parameters", "experiment", "positions", "velocities"):
        assert getattr(hit, attr) == getattr(fresh, attr), attr
    assert hit.source_files == fresh.source_files
    # the same operations: identical generated C for the ODE and the residual, identical values
    assert _c_code(hit.ode) == _c_code(fresh.ode)
    assert _c_code(hit.residual) == _c_code(fresh.residual)
    rng = np.random.default_rng(3)
    p = fresh.parameter_vector()
    for _ in range(20):
        x, u = rng.normal(size=fresh.x.numel()), rng.normal(size=fresh.u.numel()) * 20
        qdd = rng.normal(size=fresh.qdd.numel())
        n = len(fresh.positions)
        assert np.array_equal(np.array(hit.ode(x, u, p)), np.array(fresh.ode(x, u, p)))
        assert np.array_equal(np.array(hit.output(x, u, p)), np.array(fresh.output(x, u, p)))
        assert np.array_equal(np.array(hit.residual(x[:n], x[n:], qdd, u, p)),
                              np.array(fresh.residual(x[:n], x[n:], qdd, u, p)))


def test_changed_source_is_translated_anew(cache, tmp_path):
    pkg = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, pkg)
    translate = Counting()
    before = cached_plant(MODEL, pkg, translate)
    # another default of the A2 rotor inertia in the source: another key, so another entry and the new value
    target = pkg / "LWRPitch" / "LWR4PlusPitch.mo"
    text = target.read_text()
    target.write_text(text.replace('Jr1(unit="kg.m2", min=0) = 2.0', 'Jr1(unit="kg.m2", min=0) = 2.1', 1))
    assert target.read_text() != text, "the test's edit must change the source"
    after = cached_plant(MODEL, pkg, translate)
    assert translate.calls == 2 and len(_entries(cache)) == 2
    assert before.parameter_vector().tolist() != after.parameter_vector().tolist()


def test_unreadable_entry_is_rebuilt(cache):
    translate = Counting()
    good = cached_plant(MODEL, MODELICA_DIR, translate)
    (entry,) = _entries(cache)
    entry.write_text(entry.read_text()[:1000])          # truncated, as by a full disk
    again = cached_plant(MODEL, MODELICA_DIR, translate)
    assert translate.calls == 2
    assert again.parameters == good.parameters
    cached_plant(MODEL, MODELICA_DIR, translate)        # rewritten whole: a hit again
    assert translate.calls == 2


def test_cache_off_and_modelica_error_write_nothing(cache, tmp_path, monkeypatch):
    pkg = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, pkg)
    target = next(iter(sorted(pkg.rglob("*.mo"))))
    target.write_text(target.read_text() + "\nmodel Broken\n  Real x\nend Broken;\n")   # missing ';'
    with pytest.raises(ModelicaError):
        cached_plant(MODEL, pkg, Counting())
    assert _entries(cache) == []
    monkeypatch.setenv("PLANT_CACHE", "off")
    translate = Counting()
    cached_plant(MODEL, MODELICA_DIR, translate)
    cached_plant(MODEL, MODELICA_DIR, translate)
    assert translate.calls == 2 and _entries(cache) == []


def test_old_entries_are_pruned_and_a_hit_counts_as_use(cache, tmp_path):
    """Every source edit makes a new key: only the KEEP most recently used entries of a model stay, another
    model's entries and a running process's temporary file are left alone, a killed process's is removed."""
    import os
    import time

    from model import plant_cache

    translate = Counting()
    cached_plant(MODEL, MODELICA_DIR, translate)
    (real,) = _entries(cache)
    now = time.time()
    old = []
    for i in range(plant_cache.KEEP + 3):           # entries of earlier sources, the oldest first
        p = cache / f"{MODEL}-old{i:02d}.json"
        shutil.copy(real, p)
        os.utime(p, (now - 1000 + i, now - 1000 + i))
        old.append(p)
    os.utime(real, (now - 2000, now - 2000))        # the oldest, but a hit marks it used
    cached_plant(MODEL, MODELICA_DIR, translate)
    assert translate.calls == 1
    other = cache / "Other.Model-abc.json"
    shutil.copy(real, other)
    stale_tmp, live_tmp = cache / f".{MODEL}-x.json.1.tmp", cache / f".{MODEL}-y.json.2.tmp"
    for p in (stale_tmp, live_tmp):
        p.write_text("{")
    os.utime(stale_tmp, (now - 2 * plant_cache.STALE_TMP_S,) * 2)

    pkg = tmp_path / "modelica"                     # an edited source: a new entry, then the pruning
    shutil.copytree(MODELICA_DIR, pkg)
    target = pkg / "LWRPitch" / "LWR4PlusPitch.mo"
    target.write_text(target.read_text().replace('Jr1(unit="kg.m2", min=0) = 2.0', 'Jr1(unit="kg.m2", min=0) = 2.1', 1))
    cached_plant(MODEL, pkg, translate)
    assert translate.calls == 2
    left = {p.name for p in cache.iterdir()}
    mine = sorted(n for n in left if n.startswith(MODEL))
    assert len(mine) == plant_cache.KEEP
    assert real.name in mine, "the entry used a moment ago is kept"
    assert {p.name for p in old[-(plant_cache.KEEP - 2):]} <= left and old[0].name not in left
    assert other.name in left and live_tmp.name in left and stale_tmp.name not in left
    cached_plant(MODEL, MODELICA_DIR, translate)    # still a hit
    assert translate.calls == 2
