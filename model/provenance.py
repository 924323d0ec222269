"""The plant a plan was made for: every parameter's value and the plant's equations at fixed probe states.

A plan holds for the plant it was planned on only. plan.json records `plant_record(plant, p)` (planner/outputs.py,
field `plant.record`); the co-simulation compares it with the plant it loads from the Modelica source
(`record_differences`, cosim/plan.py) and refuses a plan made before that source changed, a mass edited or an
equation rewritten, instead of co-simulating it against another robot and reporting the difference as the plan's
tracking error and limit violations.

Data (`plant.record` in plan.json):
- `parameters`: the value of every parameter of the plant, by name, as the planner's dynamics used it (the
  declared defaults with the plan's overrides and its Ks);
- `probe`: the ODE xdot = f(x, u, p) and the outputs y = h(x, u, p) (model/plant.py) at PROBE_POINTS fixed
  states and inputs, with those parameter values, by variable name: `states`, `inputs`, `outputs` name the
  columns of `x`, `u`, `xdot`, `y`. An edited equation changes them; a cosmetic edit (a comment, a
  description, the order of the declarations) does not.

The probe states are the states' start values shifted by up to 0.3 (rad, rad/s for the chains here) and the
inputs up to 5 (N m), on a fixed pattern: points where every term of the equations is non-zero, not the rest
pose where gravity alone acts. They are written into the record, so a reader needs no copy of this rule.
"""
from __future__ import annotations

import math
import os

import numpy as np

PROBE_POINTS = 3
# the relative tolerance of the probe's comparison: the same equations agree to round-off (1e-15 relative); an
# edited coefficient moves them by far more
PROBE_RTOL = 1e-9


def source_folder(plant) -> str:
    """The folder of the Modelica files the plant was translated from (for messages)."""
    return os.path.commonpath([str(f.parent) for f in plant.source_files]) if plant.source_files else "?"


def probe_points(plant) -> tuple[np.ndarray, np.ndarray]:
    """(x, u): PROBE_POINTS rows of states and inputs (module docstring)."""
    n, m = len(plant.states), len(plant.inputs)
    rows = np.arange(1, PROBE_POINTS + 1)[:, None]
    x = plant.start_vector()[None, :] + 0.3 * np.sin(1.3 * rows * np.arange(1, n + 1)[None, :])
    u = 5.0 * np.cos(0.7 * rows * np.arange(1, m + 1)[None, :])
    return x, u


def _evaluate(plant, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xdot = np.array([np.asarray(plant.ode(xi, ui, p)).ravel() for xi, ui in zip(x, u)])
    y = np.array([np.asarray(plant.output(xi, ui, p)).ravel() for xi, ui in zip(x, u)])
    return xdot, y


def plant_record(plant, p) -> dict:
    """plan.json's `plant.record` for the parameter vector `p` (in `plant.parameter_names` order)."""
    p = np.asarray(p, dtype=float).ravel()
    x, u = probe_points(plant)
    xdot, y = _evaluate(plant, x, u, p)
    # a point outside the equations' domain (a plant of its own with a sqrt or a log) is left out: a record holds
    # finite numbers only
    keep = np.all(np.isfinite(xdot), axis=1) & np.all(np.isfinite(y), axis=1)
    x, u, xdot, y = x[keep], u[keep], xdot[keep], y[keep]
    return {
        "parameters": {name: float(v) for name, v in zip(plant.parameter_names, p)},
        "probe": {"states": plant.state_names, "inputs": plant.input_names, "outputs": plant.output_names,
                  "x": x.tolist(), "u": u.tolist(), "xdot": xdot.tolist(), "y": y.tolist()},
    }


def _names(plant_names: list[str], recorded, what: str, of: str) -> list[str]:
    recorded = list(recorded)
    if sorted(recorded) == sorted(plant_names):
        return []
    gone = [n for n in recorded if n not in plant_names]
    new = [n for n in plant_names if n not in recorded]
    said = []
    if gone:
        said.append(f"{of}'s {what} {', '.join(gone)} are not the model's")
    if new:
        said.append(f"the model's {what} {', '.join(new)} are not {of}'s")
    return ["; ".join(said)]


def _table(probe: dict, key: str, rows: int, cols: int) -> np.ndarray:
    try:
        a = np.asarray(probe.get(key), dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (rows, cols) or not np.all(np.isfinite(a)):
        got = "no table of numbers" if a is None else f"shape {a.shape}" if a.shape != (rows, cols) else "not finite"
        raise ValueError(f"probe.{key} must be {rows} x {cols} finite numbers ({key} of each probe point), got {got}")
    return a


def record_differences(plant, record: dict, parameters_set: dict[str, float], of: str = "the plan") -> list[str]:
    """What differs between the plant a plan was made for (`record`, plan.json `plant.record`) and `plant`.

    `of` names the record's side in the messages ("the plan"; "the FMU" for an FMU's record, export/plant_record.py).

    `parameters_set` are the values the co-simulation sets from the plan (its overrides and Ks): the other
    parameters take the plant's declared defaults, which must be the planned values. The equations are
    compared with the plan's own values of every parameter. [] when the plant is the planned one. A malformed
    record is a ValueError naming the field.
    """
    if not isinstance(record, dict) or not isinstance(record.get("parameters"), dict) \
            or not isinstance(record.get("probe"), dict):
        raise ValueError("must be an object with the objects `parameters` and `probe`")
    values = {}
    for name, v in record["parameters"].items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f'parameters["{name}"] must be a finite number, got {v!r}')
        values[name] = float(v)
    problems = _names(plant.parameter_names, values, "parameters", of)
    if problems:
        return problems
    declared = dict(zip(plant.parameter_names, plant.parameter_vector()))
    units = {v.name: f" {v.unit}" if v.unit else "" for v in plant.parameters}
    for name in plant.parameter_names:
        if name in parameters_set:
            continue
        planned, now = values[name], declared[name]
        if abs(planned - now) > PROBE_RTOL * max(1.0, abs(planned)):
            problems.append(f"{name} = {now:g}{units[name]} in the model, {planned:g}{units[name]} in {of}")
    probe = record["probe"]
    for key, names, what in (("states", plant.state_names, "states"), ("inputs", plant.input_names, "inputs"),
                             ("outputs", plant.output_names, "outputs")):
        if not isinstance(probe.get(key), list) or not all(isinstance(s, str) for s in probe[key]):
            raise ValueError(f"probe.{key} must be a list of variable names")
        renamed = _names(names, probe[key], what, of)
        if renamed:     # another model's variables: nothing to compare the equations by
            return problems + renamed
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
    p = np.array([values[n] for n in plant.parameter_names])
    xdot, y = _evaluate(plant, x[:, si], u[:, ui], p)
    differ = []
    for got, rec, names, what in ((xdot, xdot_rec[:, si], plant.state_names, "state derivatives"),
                                  (y, y_rec[:, yi], plant.output_names, "outputs")):
        scale = np.maximum(1.0, np.abs(rec).max(axis=1, keepdims=True))
        off = np.abs(got - rec) / scale
        if off.max() > PROBE_RTOL:
            r, c = np.unravel_index(int(np.argmax(off)), off.shape)
            label = f"der({names[c]})" if what == "state derivatives" else names[c]
            differ.append(f"{label} at probe point {r + 1} is {got[r, c]:.9g} in the model, {rec[r, c]:.9g} in "
                          f"{of} ({int((off > PROBE_RTOL).sum())} of {off.size} probe values of the {what} differ)")
    if differ:
        problems.append("its equations differ: " + "; ".join(differ))
    return problems
