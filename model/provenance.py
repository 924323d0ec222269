"""The plant a plan was made for: every parameter's value and the plant's equations at fixed probe points.

A plan holds for the plant it was planned on only. plan.json records `plant_record(plant, p)` (planner/outputs.py,
field `plant.record`), and both FMUs the record of their plant (export/plant_record.py); the co-simulation compares
them with the plant it loads from the Modelica source (`record_differences`, cosim/plan.py and cosim/run.py) and
refuses a plan or an FMU made before that source changed, a mass edited or an equation rewritten, instead of
co-simulating it against another robot and reporting the difference as the plan's tracking error and limit
violations. An FMU without a record (another tool's) is evaluated at the source's probe points itself, where it can
be (a Model Exchange FMU: cosim/run.py, `probe_value_differences`).

Data (`plant.record`):
- `parameters`: the value of every parameter of the plant, by name, as the planner's dynamics used it (the
  declared defaults with the plan's overrides and its Ks; an FMU's: its declared defaults);
- `probe`: the ODE xdot = f(x, u, p) and the outputs y = h(x, u, p) (model/plant.py) at PROBE_POINTS fixed
  states and inputs and at the probe's own parameter values `parameters`, all by name: `states`, `inputs`,
  `outputs` name the columns of `x`, `u`, `xdot`, `y`. An edited equation changes them; a cosmetic edit (a
  comment, a description, the order of the declarations) does not.

The probe points are the states' start values shifted by up to 0.3 (rad, rad/s for the chains here), the inputs
up to 5 (N m), and every parameter moved off its value, 0 included (`probe_parameters`): where every term of the
equations is non-zero. At the planned values the friction terms are 0 (the planner plans on a friction-free
plant), so an edited friction law, which the realistic scenarios turn on, would pass unseen. The points are
written into the record, so a reader needs no copy of this rule.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from collections import Counter

import numpy as np

PROBE_POINTS = 3
# the relative tolerance of the comparisons: the same equations agree to round-off (1e-15 relative) and a
# parameter written with repr's 17 digits exactly; another tool may round to 15 digits; an edit moves them by far more
PROBE_RTOL = 1e-9


def json_digest(fields: dict) -> str:
    """SHA-256 of `fields` as JSON with sorted keys and no spaces: plan.json's `seal` (planner/outputs.py writes
    it, cosim/plan.py checks it), the same for any JSON that reads back to the same values."""
    return hashlib.sha256(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def source_folder(plant) -> str:
    """The folder of the Modelica package that declares the plant's model (for messages): the package folder (or
    file) of the model name's top-level package, among the files it was translated from."""
    top = plant.name.split(".")[0]
    for f in plant.source_files:
        if f.stem == top and f.suffix == ".mo":     # a package in one file
            return str(f)
        root = f.parent     # up through the folders that are packages (hold a package.mo): the package's own root,
        while (root.parent / "package.mo").is_file():   # not an outer folder of the same name (.../LWRPitch/modelica/)
            root = root.parent
        if root.name == top and (root / "package.mo").is_file():
            return str(root)
    return os.path.commonpath([str(f.parent) for f in plant.source_files]) if plant.source_files else "?"


def probe_points(plant) -> tuple[np.ndarray, np.ndarray]:
    """(x, u): PROBE_POINTS rows of states and inputs (module docstring)."""
    n, m = len(plant.states), len(plant.inputs)
    rows = np.arange(1, PROBE_POINTS + 1)[:, None]
    x = plant.start_vector()[None, :] + 0.3 * np.sin(1.3 * rows * np.arange(1, n + 1)[None, :])
    u = 5.0 * np.cos(0.7 * rows * np.arange(1, m + 1)[None, :])
    return x, u


def probe_parameters(plant, p) -> np.ndarray:
    """`p` with every parameter moved off its value, by 10 % of it plus 0.05 (in its own unit), and kept inside its
    declared range: no term of the equations is 0 at the probe points."""
    p = np.asarray(p, dtype=float).ravel()
    lo = np.array([v.min for v in plant.parameters])
    hi = np.array([v.max for v in plant.parameters])
    moved = p + 0.1 * np.abs(p) + 0.05
    return np.where(moved <= hi, moved, np.maximum(lo, p - 0.1 * np.abs(p) - 0.05))


def _evaluate(plant, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xdot = np.array([np.asarray(plant.ode(xi, ui, p)).ravel() for xi, ui in zip(x, u)])
    y = np.array([np.asarray(plant.output(xi, ui, p)).ravel() for xi, ui in zip(x, u)])
    return xdot, y


def plant_record(plant, p) -> dict:
    """The record (module docstring) of `plant` at the parameter vector `p` (in `plant.parameter_names` order)."""
    p = np.asarray(p, dtype=float).ravel()
    x, u = probe_points(plant)
    p_probe = probe_parameters(plant, p)
    xdot, y = _evaluate(plant, x, u, p_probe)
    # a point outside the equations' domain (a plant of its own with a sqrt or a log) is left out: a record holds
    # finite numbers only
    keep = np.all(np.isfinite(xdot), axis=1) & np.all(np.isfinite(y), axis=1)
    x, u, xdot, y = x[keep], u[keep], xdot[keep], y[keep]
    return {
        "parameters": {name: float(v) for name, v in zip(plant.parameter_names, p)},
        "probe": {"states": plant.state_names, "inputs": plant.input_names, "outputs": plant.output_names,
                  "parameters": {name: float(v) for name, v in zip(plant.parameter_names, p_probe)},
                  "x": x.tolist(), "u": u.tolist(), "xdot": xdot.tolist(), "y": y.tolist()},
    }


def _names(plant_names: list[str], recorded, what: str, of: str) -> list[str]:
    """[] if `recorded` names the same variables as `plant_names` (in any order), else one problem saying how not."""
    recorded = list(recorded)
    twice = sorted(n for n, k in Counter(recorded).items() if k > 1)
    gone = [n for n in recorded if n not in plant_names]
    new = [n for n in plant_names if n not in recorded]
    said = []
    if gone:
        said.append(f"{of}'s {what} {', '.join(gone)} are not the model's")
    if new:
        said.append(f"the model's {what} {', '.join(new)} are not {of}'s")
    if twice:
        said.append(f"{of} names the {what} {', '.join(twice)} more than once")
    return ["; ".join(said)] if said else []


def parameter_differences(plant, values: dict[str, float], skip=(), of: str = "the plan") -> list[str]:
    """'name = declared in the model, value in `of`' for each of `values` (by parameter name; names the plant does not
    declare are left out) that is not the plant's declared default, except those in `skip`."""
    declared = dict(zip(plant.parameter_names, plant.parameter_vector()))
    units = {v.name: f" {v.unit}" if v.unit else "" for v in plant.parameters}
    out = []
    for name, value in values.items():
        if name in skip or name not in declared:
            continue
        now = declared[name]
        if abs(value - now) > PROBE_RTOL * max(1.0, abs(value)):
            out.append(f"{name} = {now:g}{units[name]} in the model, {value:g}{units[name]} in {of}")
    return out


def _numbers(table, field: str) -> dict[str, float]:
    if not isinstance(table, dict):
        raise ValueError(f"{field} must be an object parameter name -> value")
    out = {}
    for name, v in table.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f'{field}["{name}"] must be a finite number, got {v!r}')
        out[name] = float(v)
    return out


def _table(probe: dict, key: str, rows: int, cols: int) -> np.ndarray:
    try:
        a = np.asarray(probe.get(key), dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (rows, cols) or not np.all(np.isfinite(a)):
        got = "no table of numbers" if a is None else f"shape {a.shape}" if a.shape != (rows, cols) else "not finite"
        raise ValueError(f"probe.{key} must be {rows} x {cols} finite numbers ({key} of each probe point), got {got}")
    return a


def record_differences(plant, record: dict, parameters_set=(), of: str = "the plan") -> list[str]:
    """What differs between the plant of `record` (plan.json `plant.record`, or an FMU's) and `plant`.

    `parameters_set` names the parameters that the co-simulation sets itself (the plan's overrides and Ks, a
    scenario's friction and parameters, [plant] fmu_parameters; for an FMU's record also a scenario's mismatch,
    which scales the declared value and so is compared for a plan's): the others take the plant's declared
    defaults, which must be the recorded values. The equations are compared at the record's probe points. `of` names the record's side in the
    messages ("the plan", "the FMU"). [] when the plant is the recorded one. A malformed record is a ValueError
    naming the field.
    """
    if not isinstance(record, dict) or not isinstance(record.get("probe"), dict):
        raise ValueError("must be an object with the objects `parameters` and `probe`")
    values = _numbers(record.get("parameters"), "parameters")
    problems = _names(plant.parameter_names, values, "parameters", of)
    if problems:
        return problems
    problems = parameter_differences(plant, values, skip=set(parameters_set), of=of)
    probe = record["probe"]
    for key, names, what in (("states", plant.state_names, "states"), ("inputs", plant.input_names, "inputs"),
                             ("outputs", plant.output_names, "outputs")):
        if not isinstance(probe.get(key), list) or not all(isinstance(s, str) for s in probe[key]):
            raise ValueError(f"probe.{key} must be a list of variable names")
        renamed = _names(names, probe[key], what, of)
        if renamed:     # another model's variables: nothing to compare the equations by
            return problems + renamed
    p_probe = _numbers(probe.get("parameters"), "probe.parameters")
    if sorted(p_probe) != sorted(plant.parameter_names):
        raise ValueError("probe.parameters must name every parameter of the record once")
    if not isinstance(probe.get("x"), list):
        raise ValueError(f"probe.x must be a table of states (one row per probe point), got {probe.get('x')!r}")
    rows = len(probe["x"])
    if rows == 0:       # no probe point inside the equations' domain (plant_record): nothing to compare
        return problems
    x = _table(probe, "x", rows, len(probe["states"]))
    u = _table(probe, "u", rows, len(probe["inputs"]))
    xdot_rec = _table(probe, "xdot", rows, len(probe["states"]))
    y_rec = _table(probe, "y", rows, len(probe["outputs"]))
    # the model's order of the variables, whatever the record's
    si = [probe["states"].index(n) for n in plant.state_names]
    ui = [probe["inputs"].index(n) for n in plant.input_names]
    yi = [probe["outputs"].index(n) for n in plant.output_names]
    xdot, y = _evaluate(plant, x[:, si], u[:, ui], np.array([p_probe[n] for n in plant.parameter_names]))
    differ = [d for d in (probe_value_differences(xdot, xdot_rec[:, si], plant.state_names, "state derivatives", of),
                          probe_value_differences(y, y_rec[:, yi], plant.output_names, "outputs", of)) if d]
    if differ:
        problems.append("its equations differ: " + "; ".join(differ))
    return problems


def probe_value_differences(model: np.ndarray, other: np.ndarray, names: list[str], what: str, of: str) -> str | None:
    """None if the model's values at the probe points (rows; columns `names`) agree with `of`'s to PROBE_RTOL
    (relative to each point's largest value), else one sentence naming the worst and counting the others. `what`
    is "state derivatives" (named der(x)) or "outputs"."""
    scale = np.maximum(1.0, np.abs(other).max(axis=1, keepdims=True))
    off = np.abs(model - other) / scale
    if off.max() <= PROBE_RTOL:     # NaN where either is not finite there: differs too
        return None
    off = np.where(np.isfinite(off), off, np.inf)
    r, c = np.unravel_index(int(np.argmax(off)), off.shape)
    label = f"der({names[c]})" if what == "state derivatives" else names[c]
    return (f"{label} at probe point {r + 1} is {model[r, c]:.9g} in the model, {other[r, c]:.9g} in {of} "
            f"({int((off > PROBE_RTOL).sum())} of {off.size} probe values of the {what} differ)")
