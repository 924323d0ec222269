"""The planner's output as the co-simulation reads it: out/plan/plan.json + out/plan/trajectory.csv.

Input: a plan directory (written by `python -m planner`):
- trajectory.csv at 1 kHz, columns t, q1..qn, dq1..dqn, ddq1..ddqn, delta<j>, ddelta<j>
  (motor angle/velocity of each elastic joint j), tau1..taun (planned motor torques);
- plan.json: plant model name, plant parameter values used (e.g. the optimised wrist.Ks),
  release instant and state (eq. (2)-(4)), theta_e and psi (eq. (16)), the limits used,
  the planned distance.
Output: a `Plan` (arrays in SI units, radians) checked against the CasADi plant:
model name, parameter names, joint count. Any mismatch raises `PlanMismatch` naming
the file and field.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd


class PlanMismatch(ValueError):
    pass


@dataclass
class Limits:
    q_min: np.ndarray  # rad, per joint
    q_max: np.ndarray
    dq_max: np.ndarray  # rad/s, per joint (link side, the compliant one included, paper IV.A)
    tau_max: np.ndarray  # N.m, per motor
    tau_rate_max: np.ndarray | None = None  # N.m/s
    motor_q_min: np.ndarray | None = None  # rad, per elastic joint motor
    motor_q_max: np.ndarray | None = None
    motor_dq_max: np.ndarray | None = None

    def as_dict(self) -> dict:
        return {k: (None if v is None else np.asarray(v).tolist()) for k, v in self.__dict__.items()}


@dataclass
class Plan:
    directory: Path
    model: str
    parameters: dict[str, float]  # plant parameter values the planner used (overrides of the defaults)
    t: np.ndarray  # (N,)
    q: np.ndarray  # (N, n)
    dq: np.ndarray
    ddq: np.ndarray
    motor_q: np.ndarray  # (N, m)
    motor_dq: np.ndarray
    tau: np.ndarray  # (N, n)
    release_time: float
    release_q: np.ndarray
    release_dq: np.ndarray
    release_ee: np.ndarray  # x, z, xd, zd at release
    psi: float  # release angle [rad]
    theta_e: float  # path variable at release [m] (eq. (16))
    planned_distance: float  # m, eq. (2)
    limits: Limits
    raw: dict = field(repr=False, default_factory=dict)
    swing: np.ndarray | None = None  # per sample: True on the VHC swing segment (trajectory.csv `segment`)

    @property
    def n_joints(self) -> int:
        return self.q.shape[1]


def _first(d: dict, *keys, where: str, required=True, default=None):
    for k in keys:
        cur = d
        ok = True
        for part in k.split("."):
            if isinstance(cur, dict) and part in cur:
                cur = cur[part]
            else:
                ok = False
                break
        if ok and cur is not None:
            return cur
    if required:
        raise PlanMismatch(f"{where}: field {' / '.join(keys)} is missing")
    return default


def _vec(v, n, where, name, deg=False):
    try:
        a = np.atleast_1d(np.asarray(v, dtype=float))
    except (TypeError, ValueError):
        raise PlanMismatch(f"{where}: {name} must be a number or list of numbers, got {v!r}") from None
    if a.size == 1 and n > 1:
        a = np.full(n, float(a[0]))
    if a.size != n:
        raise PlanMismatch(f"{where}: {name} has {a.size} entries, expected {n}")
    return np.radians(a) if deg else a


def _limits(raw: dict, n: int, m: int, where: str) -> Limits:
    lim = _first(raw, "limits", where=where)
    w = f"{where} [limits]"

    def get(names, size, required=True):
        for name in names:
            if name in lim and lim[name] is not None:
                return _vec(lim[name], size, w, name, deg=name.endswith("_deg") or name.endswith("_deg_s"))
        if required:
            raise PlanMismatch(f"{w}: none of {names} given")
        return None

    return Limits(
        q_min=get(["q_min", "q_min_deg"], n), q_max=get(["q_max", "q_max_deg"], n),
        dq_max=get(["qd_max", "dq_max", "qd_max_deg_s", "dq_max_deg_s"], n),
        tau_max=get(["tau_max"], n), tau_rate_max=get(["tau_rate_max", "dtau_max"], n, required=False),
        motor_q_min=get(["motor_q_min", "motor_q_min_deg"], m, required=False),
        motor_q_max=get(["motor_q_max", "motor_q_max_deg"], m, required=False),
        motor_dq_max=get(["motor_qd_max", "motor_dq_max", "motor_qd_max_deg_s"], m, required=False),
    )


def load_plan(directory: str | Path, plant=None) -> Plan:
    """Read and check a plan directory; with `plant` (model.Plant) also check it matches the plant."""
    directory = Path(directory)
    pj, tc = directory / "plan.json", directory / "trajectory.csv"
    if directory.is_file():
        raise PlanMismatch(f"plan {directory} is a file: give the planner's output folder (the one that holds "
                           f"plan.json and trajectory.csv, e.g. {directory.parent})")
    for f in (pj, tc):
        if not f.is_file():
            raise PlanMismatch(f"plan file {f} does not exist (run `make plan`)")
    try:
        raw = json.loads(pj.read_text())
    except json.JSONDecodeError as exc:
        raise PlanMismatch(f"{pj} is not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise PlanMismatch(f"{pj}: expected a JSON object")
    try:
        df = pd.read_csv(tc)
    except Exception as exc:  # noqa: BLE001 - any parse failure of the CSV is a broken plan
        raise PlanMismatch(f"{tc} cannot be read as CSV: {exc}") from None
    where = str(pj)
    cols = list(df.columns)
    n = len([c for c in cols if c.startswith("q") and c[1:].isdigit()])
    motors = sorted({int(c[5:]) for c in cols if c.startswith("delta") and c[5:].isdigit()})
    if n == 0:
        raise PlanMismatch(f"{tc}: no joint columns q1..qn")
    need = (["t"] + [f"q{i}" for i in range(1, n + 1)] + [f"dq{i}" for i in range(1, n + 1)]
            + [f"tau{i}" for i in range(1, n + 1)] + [f"delta{j}" for j in motors] + [f"ddelta{j}" for j in motors])
    missing = [c for c in need if c not in cols]
    if missing:
        raise PlanMismatch(f"{tc}: columns {missing} are missing (has {cols})")
    arr = df[need].to_numpy(dtype=float)
    if not np.all(np.isfinite(arr)):
        # name the first bad cell: an empty one is a truncated or hand-edited file (its line, header = line 1)
        r, c = map(int, np.argwhere(~np.isfinite(arr))[0])
        raise PlanMismatch(f"{tc}: line {r + 2}, column {need[c]} is empty or not a finite number "
                           f"({int((~np.isfinite(arr)).any(axis=1).sum())} such rows): truncated or edited?")
    t = df["t"].to_numpy(float)
    if len(t) < 3 or np.any(np.diff(t) <= 0):
        raise PlanMismatch(f"{tc}: time column t must be increasing with at least 3 samples")
    if abs(t[0]) > 1e-9:
        raise PlanMismatch(f"{tc}: the trajectory must start at t = 0 (starts at {t[0]})")
    ddq = (df[[f"ddq{i}" for i in range(1, n + 1)]].to_numpy(float) if all(f"ddq{i}" in cols for i in range(1, n + 1))
           else np.gradient(df[[f"dq{i}" for i in range(1, n + 1)]].to_numpy(float), t, axis=0))

    model = _first(raw, "plant.model", "plant_name", "model", "plant", where=where)
    if isinstance(model, dict):
        model = _first(model, "model", "name", where=where)
    params = _first(raw, "plant.parameters_used", "parameters", "plant.parameters", "plant.parameter_overrides", where=where,
                    required=False, default={})
    if not isinstance(params, dict):
        raise PlanMismatch(f"{where}: parameters must be an object name -> value")
    params = {k: float(v) for k, v in params.items()}
    rel = _first(raw, "release", where=where, required=False, default={}) or {}
    release_time = float(_first(raw, "release.t_e", "release_time", "release.t", "timing.t_e", where=where,
                                required=False, default=t[-1]))
    # the 1 kHz samples may stop just short of the release instant (at most one sample)
    if not (t[0] < release_time <= t[-1] + 1.0001 * (t[-1] - t[-2])):
        raise PlanMismatch(f"{where}: release time {release_time} s is outside the trajectory [{t[0]}, {t[-1]}] s")
    psi = float(_first(raw, "release.psi", "psi", where=where))
    theta_e = _first(raw, "release.theta_e", "theta_e", where=where, required=False)
    planned = _first(raw, "distance.planned", "planned_distance", "planned_distance_m", where=where)
    if not isinstance(planned, (int, float)) or not math.isfinite(planned):
        raise PlanMismatch(f"{where}: the planned distance must be a number, got {planned!r}")
    planned = float(planned)
    ee = np.array([float(_first(rel, k, f"{k}_e", where=where + " [release]")) for k in ("x", "z", "xd", "zd")])
    q_e = _vec(_first(rel, "q_e", "q", where=where + " [release]"), n, where, "release.q_e")
    dq_e = _vec(_first(rel, "qd_e", "dq_e", "qd", where=where + " [release]"), n, where, "release.qd_e")
    plan = Plan(
        directory=directory, model=str(model), parameters=params, t=t,
        q=df[[f"q{i}" for i in range(1, n + 1)]].to_numpy(float), dq=df[[f"dq{i}" for i in range(1, n + 1)]].to_numpy(float),
        ddq=ddq, motor_q=df[[f"delta{j}" for j in motors]].to_numpy(float),
        motor_dq=df[[f"ddelta{j}" for j in motors]].to_numpy(float),
        tau=df[[f"tau{i}" for i in range(1, n + 1)]].to_numpy(float),
        release_time=release_time, release_q=q_e, release_dq=dq_e, release_ee=ee, psi=psi,
        theta_e=float(theta_e) if theta_e is not None else float("nan"), planned_distance=planned,
        limits=_limits(raw, n, len(motors), where), raw=raw,
    )
    plan.swing = df["segment"].to_numpy() == "swing" if "segment" in cols else None
    if math.isnan(plan.theta_e) and plant is not None:
        lengths, z0 = chain_geometry(plant, params, n)
        plan.theta_e = float(path_variable(q_e[None, :], psi, lengths, z0)[0])
    if plant is not None:
        check_against_plant(plan, plant)
    return plan


def chain_geometry(plant, params: dict, n: int) -> tuple[np.ndarray, float]:
    """Link lengths l[1..n] and shoulder height z0 of the planar chain (plant parameters, eq. (15))."""
    p = plant.parameter_vector(params)
    names = plant.parameter_names
    try:
        lengths = np.array([p[names.index(f"l[{i}]")] for i in range(1, n + 1)])
    except ValueError:
        raise PlanMismatch(f"plant {plant.name} has no link lengths l[1..{n}]") from None
    return lengths, float(p[names.index("z0")]) if "z0" in names else 0.0


def check_against_plant(plan: Plan, plant) -> None:
    """The plan must be for this plant: same model, known parameter names, same number of joints and motors."""
    where = str(plan.directory / "plan.json")
    if plan.model != plant.name:
        raise PlanMismatch(f"{where}: the plan is for model '{plan.model}', the plant is '{plant.name}'")
    unknown = sorted(set(plan.parameters) - set(plant.parameter_names))
    if unknown:
        raise PlanMismatch(f"{where}: parameters {unknown} are not parameters of {plant.name}")
    if plan.n_joints != len(plant.input_names):
        raise PlanMismatch(f"{where}: the plan has {plan.n_joints} joints, {plant.name} has {len(plant.input_names)} inputs")
    n_motor = len(plant.positions) - plan.n_joints
    if plan.motor_q.shape[1] != n_motor:
        raise PlanMismatch(f"{where}: the plan has {plan.motor_q.shape[1]} motor columns, {plant.name} has {n_motor} elastic joints")


def path_variable(q: np.ndarray, psi: float, lengths: np.ndarray, z0: float = 0.0) -> np.ndarray:
    """theta = x cos(psi) + z sin(psi): the ball position projected on the release direction (Fig. 1).

    With x, z of eq. (15) this is eq. (16), sum_k l_k cos(q_1 + ... + q_k - psi), plus the constant
    z0 sin(psi) of the shoulder height z0 = h + l0 (the planner's theta, measured from the floor origin).
    """
    phi = np.cumsum(q, axis=1)
    return np.sum(lengths[None, :] * np.cos(phi - psi), axis=1) + z0 * math.sin(psi)
