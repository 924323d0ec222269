"""The planner's output as the co-simulation reads it: out/plan/plan.json + out/plan/trajectory.csv.

Input: a plan directory (written by `python -m planner`):
- trajectory.csv at 1 kHz, columns t, q1..qn, dq1..dqn, ddq1..ddqn, delta<j>, ddelta<j>
  (motor angle/velocity of each elastic joint j), tau1..taun (planned motor torques);
- plan.json: plant model name, plant parameter values used (e.g. the optimised wrist.Ks),
  release instant and state (eq. (2)-(4)), theta_e and psi (eq. (16)), the limits used,
  the planned distance, and the payload that leaves the arm at the release (release.payload: the plant
  parameter of the ball's mass, cosim/payload_release.py; null or absent: none).
- plan.json `files` (when present): the SHA-256 of trajectory.csv and braking.csv as the planner wrote them; an
  edited file, or one copied in from another plan, is refused;
- plan.json `plant.record` (when present): the plant the plan was made for (model/provenance.py), compared with
  the plant loaded now, so that a plan made before the Modelica source changed is refused.
Output: a `Plan` (arrays in SI units, radians) checked against the CasADi plant:
model name, parameter names and declared ranges, joint count. Anything the reader cannot use
raises `PlanMismatch` naming the file and the field, column or line, before any run:
- plan.json: a `format` other than one of SUPPORTED_FORMATS (a plan without `format`, like
  cosim/synthetic_plan.py's, is read by its field names); every field read must have its type
  (numbers finite, not strings or booleans; objects where objects belong); the limits must be
  finite, of the joint (or motor) count, velocity/torque/torque-rate limits > 0, min < max;
- trajectory.csv: every cell of the columns read a finite number; t increasing from 0 on a uniform
  grid whose period goes a whole number of times into the controller's tick (`[run] step`, 1 ms for the
  FRI controller: the client plays one of the plan's samples per tick), at the rate plan.json
  `timing.sample_rate` states when it states one; the trajectory must reach the release instant t_e
  (to within one sample);
- braking.csv (when plan.json `braking.planned` is true; planner/braking.py): the segment after the release
  that brings the arm to rest, with trajectory.csv's columns, continuing its time grid from the sample after
  its last one, to plan.json `braking.t_end` (within one sample) when it states one. Its samples are appended to
  the plan's (`Plan.braking_end` is the time the arm is at rest).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from model.provenance import json_digest, record_differences, source_folder

# plan.json `format` values this reader understands (planner/outputs.py writes the first)
SUPPORTED_FORMATS = ("longest-pitch-plan/1",)
# the FRI controller's cycle (the default [run] step): the client plays one of the plan's samples per tick, so the
# plan's sample period must go a whole number of times into the tick (_check_sample_rate)
CONTROLLER_RATE_HZ = 1000.0
_GRID_TOL_S = 1e-6          # off-grid tolerance of t (0.1 % of a tick; the planner writes t to 9 digits)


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
    z_min: float | None = None  # m, the floor clearance of the moving joints and the ball holder (plan.json)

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
    braking_end: float | None = None  # the time at rest after the braking segment (braking.csv); None: none planned
    pitch_samples: int | None = None  # the samples up to the release (trajectory.csv's); the rest are braking.csv's
    parameters_field: str = "parameters"  # the plan.json field the parameters were read from (for messages)
    payload: dict | None = None  # {"parameter", "mass"}: what leaves the arm at the release (plan.json release.payload)
    files_checked: list[str] | None = None  # the CSVs found to be the planner's (plan.json files); None: no digests
    g: float | None = None  # m/s^2, the gravity of eq. (2) that the planned distance used (plan.json release.g)

    @property
    def n_joints(self) -> int:
        return self.q.shape[1]


def _lookup(d: dict, *keys):
    """(key, value) of the first dotted key of `keys` present in `d` with a value that is not null, else (None, None)."""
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
            return k, cur
    return None, None


def _first(d: dict, *keys, where: str, required=True, default=None):
    key, value = _lookup(d, *keys)
    if key is not None:
        return value
    if required:
        raise PlanMismatch(f"{where}: field {' / '.join(keys)} is missing")
    return default


def _is_number(v) -> bool:
    """A JSON number (not a string, not a boolean) that fits a float (an integer of 400 digits does not)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        float(v)
    except OverflowError:
        return False
    return True


def _show(v) -> str:
    """repr of a value for a message, cut at 80 characters."""
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _number(v, where: str, name: str, positive: bool = False) -> float:
    """A JSON number, finite (json reads NaN and Infinity), > 0 if `positive`; not a string or a boolean."""
    if not _is_number(v) or not math.isfinite(v):
        raise PlanMismatch(f"{where}: {name} must be a finite number, got {_show(v)}")
    if positive and not v > 0:
        raise PlanMismatch(f"{where}: {name} must be > 0, got {_show(v)}")
    return float(v)


def _vec(v, n, where, name, deg=False, scalar_ok=True):
    """A list of n finite numbers (or, with `scalar_ok`, one number for all n)."""
    if _is_number(v) and scalar_ok:
        items = [v] * n
    elif isinstance(v, list) and all(_is_number(x) for x in v):
        items = v
    else:
        what = "a number or a list of numbers" if scalar_ok else "a list of numbers"
        raise PlanMismatch(f"{where}: {name} must be {what}, got {_show(v)}")
    a = np.array(items, dtype=float)
    if a.size != n:
        raise PlanMismatch(f"{where}: {name} has {a.size} entries, expected {n}")
    if not np.all(np.isfinite(a)):
        raise PlanMismatch(f"{where}: {name} must be finite numbers, got {_show(v)}")
    return np.radians(a) if deg else a


def _object(raw: dict, key: str, where: str) -> None:
    """plan.json `key` (dotted) must be a JSON object when present: its fields are read below."""
    value = raw
    for part in key.split("."):
        if not isinstance(value, dict) or value.get(part) is None:
            return
        value = value[part]
    if not isinstance(value, dict):
        raise PlanMismatch(f"{where}: {key} must be an object, got {_show(value)}")


def _limits(raw: dict, n: int, m: int, where: str) -> Limits:
    lim = _first(raw, "limits", where=where)
    if not isinstance(lim, dict):
        raise PlanMismatch(f"{where}: limits must be an object, got {_show(lim)}")

    def get(names, size, required=True, positive=False):
        for name in names:
            if name in lim and lim[name] is not None:
                a = _vec(lim[name], size, where, f"limits.{name}", deg=name.endswith("_deg") or name.endswith("_deg_s"))
                if positive and not np.all(a > 0):
                    # a bound |v| <= limit: a negative or zero limit leaves nothing (the controller refused it
                    # mid-run, after the run folder's .failed sibling was made)
                    raise PlanMismatch(f"{where}: limits.{name} must be > 0 for every joint (a bound on |value|), "
                                       f"got {_show(lim[name])}")
                return a
        if required:
            raise PlanMismatch(f"{where}: limits: none of {names} given")
        return None

    limits = Limits(
        q_min=get(["q_min", "q_min_deg"], n), q_max=get(["q_max", "q_max_deg"], n),
        dq_max=get(["qd_max", "dq_max", "qd_max_deg_s", "dq_max_deg_s"], n, positive=True),
        tau_max=get(["tau_max"], n, positive=True),
        tau_rate_max=get(["tau_rate_max", "dtau_max"], n, required=False, positive=True),
        motor_q_min=get(["motor_q_min", "motor_q_min_deg"], m, required=False),
        motor_q_max=get(["motor_q_max", "motor_q_max_deg"], m, required=False),
        motor_dq_max=get(["motor_qd_max", "motor_dq_max", "motor_qd_max_deg_s"], m, required=False, positive=True),
    )
    for lo, hi, name in ((limits.q_min, limits.q_max, "q"), (limits.motor_q_min, limits.motor_q_max, "motor_q")):
        if (lo is None) != (hi is None):
            raise PlanMismatch(f"{where}: limits.{name}_min and limits.{name}_max must be given together (one is missing)")
        if lo is not None and not np.all(lo < hi):
            k = int(np.argmin(hi - lo))
            raise PlanMismatch(f"{where}: limits.{name}_min must be below limits.{name}_max, entry {k + 1} is "
                               f"{lo[k]:g} >= {hi[k]:g} rad")
    if lim.get("z_min") is not None:     # the floor clearance of the joints and the ball holder: checked too
        limits.z_min = _number(lim["z_min"], where, "limits.z_min")
    return limits


def _check_format(raw: dict, where: str) -> None:
    """plan.json `format`: one this reader understands, or none (a plan read by its field names)."""
    fmt = raw.get("format")
    if fmt is None:
        return
    if not isinstance(fmt, str):
        raise PlanMismatch(f"{where}: format must be a string like {SUPPORTED_FORMATS[-1]!r}, got {_show(fmt)}")
    if fmt not in SUPPORTED_FORMATS:
        family = SUPPORTED_FORMATS[-1].rsplit("/", 1)[0]
        hint = (" (another version of the planner's format: re-plan with this project's planner, or update the "
                "co-simulation)"
                if fmt.startswith(family + "/") else " (not a plan of this project's planner)")
        raise PlanMismatch(f"{where}: format {_show(fmt)} is not supported; this reader reads "
                           f"{', '.join(map(repr, SUPPORTED_FORMATS))}{hint}")


def _read_json(pj: Path) -> dict:
    try:
        text = pj.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise PlanMismatch(f"{pj} is not UTF-8 text") from None
    except OSError as exc:
        raise PlanMismatch(f"{pj} cannot be read: {exc.strerror or exc}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanMismatch(f"{pj} is not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise PlanMismatch(f"{pj}: expected a JSON object")
    return raw


def _numeric_columns(df: pd.DataFrame, cols: list[str], tc: Path) -> np.ndarray:
    """The columns as floats; the first cell that is empty, text or not finite is named by line and column."""
    arr = df[cols].apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)  # text -> NaN
    bad = ~np.isfinite(arr)
    if not bad.any():
        return arr
    r, c = map(int, np.argwhere(bad)[0])
    rows = int(bad.any(axis=1).sum())
    # the cell as written (the parsed frame reads empty, "nan" and "NA" alike)
    try:
        cell = pd.read_csv(tc, dtype=str, keep_default_na=False)[cols[c]].iloc[r].strip()
    except Exception:  # noqa: BLE001 - only for the message
        cell = ""
    if cell == "":
        what = "is empty"
    else:
        try:
            float(cell)
            what = f"is {_show(cell)}, not a finite number"
        except ValueError:
            what = f"is {_show(cell)}, not a number"
    raise PlanMismatch(f"{tc}: line {r + 2}, column {cols[c]} {what} "
                       f"({rows} such row{'s' if rows != 1 else ''}): truncated or edited?")


def _check_sample_rate(t: np.ndarray, raw: dict, tc: Path, pj: Path, controller_step: float) -> None:
    """t on a uniform grid whose period goes a whole number of times into the controller's tick (`[run] step`),
    so that every tick plays one of the plan's own samples (the planner checks its limits at those: a 500 Hz plan
    under a 1 ms tick was interpolated into references it never checked), and at the rate plan.json states
    (timing.sample_rate), if it states one."""
    stated = (raw.get("timing") or {}).get("sample_rate")      # timing is an object when given (_object)
    if stated is not None:
        stated = _number(stated, str(pj), "timing.sample_rate", positive=True)
    dt = np.diff(t)
    period = float(np.median(dt))
    uniform = bool(np.all(np.abs(dt - period) <= _GRID_TOL_S))
    rate = 1.0 / period
    need = (f"the co-simulation's controller ticks every {controller_step * 1e3:g} ms ([run] step) and plays the "
            "plan's own samples")
    if uniform and stated is not None and abs(rate - stated) > 1e-3 * stated:
        raise PlanMismatch(f"{tc} is sampled every {period * 1e3:.6g} ms ({rate:.6g} Hz), but {pj} timing.sample_rate "
                           f"states {stated:g} Hz: resampled or edited? ({need})")
    per_tick = controller_step / period
    if uniform and (per_tick < 1 - 1e-6 or abs(per_tick - round(per_tick)) > 1e-6 * per_tick):
        origin = f" ({pj} timing.sample_rate = {stated:g} Hz)" if stated is not None else ""
        raise PlanMismatch(f"{tc} is sampled every {period * 1e3:.6g} ms ({rate:.6g} Hz){origin}; {need}: the tick "
                           f"must be a whole number of the plan's sample periods (re-plan with [output] sample_rate = "
                           f"{1.0 / controller_step:g} of the planner config, or a multiple of it)")
    nominal = controller_step / max(round(per_tick), 1)
    grid = np.arange(len(t)) * nominal
    off = np.nonzero(np.abs(t - grid) > _GRID_TOL_S)[0]
    if off.size:
        k = int(off[0])
        raise PlanMismatch(f"{tc}: line {k + 2}, t = {t[k]:.9g} s is off the plan's {1.0 / nominal:g} Hz grid "
                           f"(expected {grid[k]:.9g} s; {off.size} such rows): samples missing or edited? ({need})")


def _check_file_digests(directory: Path, raw: dict, where: str) -> list[str] | None:
    """plan.json `files` (planner/outputs.py): each CSV listed must be the file the planner wrote and verified, byte
    for byte (SHA-256). One edited, or copied in from another plan, would be played with this plan.json's release
    time, planned distance and limits. A plan without `files` (another tool's, the synthetic plan) is not checked.
    Returns the names checked, None without `files`."""
    files = raw.get("files")
    if files is None:
        return None
    checked = []
    if not isinstance(files, dict):
        raise PlanMismatch(f"{where}: field files must be an object file name -> {{\"sha256\", \"bytes\"}}, got {_show(files)}")
    for name, entry in files.items():
        if Path(name).name != name or not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            raise PlanMismatch(f"{where}: files[\"{name}\"] must be a file name in the plan folder with an object "
                               f"{{\"sha256\": hex digest, \"bytes\": size}}, got {_show(entry)}")
        path = directory / name
        if not path.is_file():
            continue        # a braking.csv that plan.json does not use is not read; one it uses is named as missing
        checked.append(name)
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"].lower():
            raise PlanMismatch(
                f"{path} is not the file that the planner wrote beside {where} (it has {len(data)} bytes, SHA-256 "
                f"{digest[:12]}...; plan.json files[\"{name}\"]: {entry.get('bytes', '?')} bytes, "
                f"{entry['sha256'][:12]}...): "
                f"edited, or copied from another plan, it would be played with this plan's release time, distance "
                f"and limits. Plan again (make plan); to co-simulate an edited trajectory all the same, delete the "
                f"`files` entry and the `seal` of plan.json")
    return checked


def _braking_samples(directory: Path, raw: dict, where: str, columns: list[str], t_plan: np.ndarray):
    """braking.csv's `columns` (trajectory.csv's, t first) as an array when plan.json `braking.planned` is true,
    else None. Its t must continue trajectory.csv's grid: a cut-short or foreign file is refused."""
    brk = raw.get("braking")
    if brk is None:
        return None
    if not isinstance(brk, dict):
        raise PlanMismatch(f"{where}: field braking must be an object, got {_show(brk)}")
    planned = brk.get("planned")
    if not isinstance(planned, bool):
        raise PlanMismatch(f"{where}: field braking.planned must be true or false, got {_show(planned)}")
    if not planned:     # [braking] enabled = false, or no braking found (plan.json braking.reason says why)
        return None
    name = brk.get("file", "braking.csv")
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise PlanMismatch(f"{where}: field braking.file must be a file name in the plan folder, got {_show(name)}")
    bc = directory / name
    if not bc.is_file():
        raise PlanMismatch(f"plan file {bc} does not exist or is not a file, but {where} has braking.planned = true "
                           "(copy the whole plan folder, or plan again)")
    try:
        df = pd.read_csv(bc)
    except Exception as exc:  # noqa: BLE001 - any parse failure of the CSV is a broken plan
        raise PlanMismatch(f"{bc} cannot be read as CSV: {exc}") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise PlanMismatch(f"{bc}: columns {missing} are missing (has {list(df.columns)})")
    arr = _numeric_columns(df, columns, bc)
    dt = t_plan[1] - t_plan[0] if len(t_plan) > 1 else 0.0
    t = arr[:, 0]
    if not len(t) or abs(t[0] - (t_plan[-1] + dt)) > _GRID_TOL_S or np.any(np.abs(np.diff(t) - dt) > _GRID_TOL_S):
        first = f"{t[0]:.9g} s" if len(t) else "no samples"
        raise PlanMismatch(f"{bc}: t must continue trajectory.csv's grid, from {t_plan[-1] + dt:.9g} s every "
                           f"{dt:.9g} s (has {first}, {len(t)} samples): not this plan's braking segment?")
    if brk.get("t_end") is not None:
        # a file cut at a line end passes the grid check, and the hold would start with the arm still moving (found:
        # 99 of the default plan's 360 samples co-simulated with 46 torque and 28 torque-rate samples over)
        t_end = _number(brk["t_end"], where, "braking.t_end")
        # within one sample, as trajectory.csv of the release: another tool may stop at the sample before the end
        if t[-1] + dt < t_end - _GRID_TOL_S:
            raise PlanMismatch(f"{bc} ends at t = {t[-1]:.9g} s ({len(t)} samples), before the braking's end "
                               f"braking.t_end = {t_end:.9g} s of {where}: cut short? (the planner's braking.csv runs "
                               "to the first sample at or after its end, where the arm is at rest)")
    return arr


def _check_seal(raw: dict, where: str) -> None:
    """plan.json `seal` (planner/outputs.py plan_seal): SHA-256 of its other fields, `files` included, as JSON with
    sorted keys and no spaces (model.provenance.json_digest). An edited plan.json had been co-simulated in
    silence: the plan's Ks doubled (a plant other than the planned one, "checks passed"), a friction the planner
    refuses, `limits.z_min` deleted (the height check gone); with `files` in it, another plan's CSVs cannot come
    with their digests. A plan without a seal (another tool's, the synthetic plan) is not checked."""
    seal = raw.get("seal")
    if seal is None:
        return
    if not isinstance(seal, dict) or not isinstance(seal.get("sha256"), str):
        raise PlanMismatch(f"{where}: field seal must be an object {{\"sha256\": hex digest}}, got {_show(seal)}")
    digest = json_digest({k: v for k, v in raw.items() if k != "seal"})
    if digest != seal["sha256"].lower():
        raise PlanMismatch(
            f"{where} is not the plan.json that the planner wrote (its fields hash to SHA-256 {digest[:12]}..., its "
            f"seal says {seal['sha256'][:12]}...): edited after planning, its plant parameters, limits or release "
            "need not be the ones the plan was solved and verified for. Plan again (make plan); to co-simulate an "
            "edited plan.json all the same, delete its `seal` field")


def load_plan(directory: str | Path, plant=None, controller_step: float = 1.0 / CONTROLLER_RATE_HZ,
              parameters_set=(), cosim_config: str | Path | None = None) -> Plan:
    """Read and check a plan directory; with `plant` (model.Plant) also check it matches the plant
    (`check_against_plant`, which leaves out the plant parameters in `parameters_set`: those a run sets to values
    of its own), and that its samples suit a controller ticking every `controller_step` s (`_check_sample_rate`).
    `cosim_config`: the run's config, named in a message that says how to plan again (make cosim COSIM_CONFIG=)."""
    directory = Path(directory)
    pj, tc = directory / "plan.json", directory / "trajectory.csv"
    if directory.is_file():
        # the folder of a plan.json given as the plan is the plan; the folder of another file (a planner config)
        # is not, and had been suggested all the same
        hint = (directory.parent if (directory.parent / "plan.json").is_file() else
                "out/plan, where `make plan` writes it, or the --out of `python -m planner`")
        raise PlanMismatch(f"plan {directory} is a file: give the planner's output folder (the one that holds "
                           f"plan.json and trajectory.csv, e.g. {hint})")
    if not directory.exists():
        raise PlanMismatch(f"plan folder {directory} does not exist (run `make plan`)")
    for f in (pj, tc):
        if f.is_dir():
            raise PlanMismatch(f"plan file {f} is a folder, not a file (the planner writes {f.name} as a file)")
        if not f.exists():
            raise PlanMismatch(f"plan file {f} does not exist (run `make plan`)")
        if not f.is_file():
            raise PlanMismatch(f"plan file {f} is not a regular file")
    raw = _read_json(pj)
    where = str(pj)
    _check_format(raw, where)          # before any field: another format's fields may mean something else
    for key in ("release", "timing", "limits"):       # their fields are read below ("plant" may be the model name)
        _object(raw, key, where)
    files_checked = _check_file_digests(directory, raw, where)
    try:
        df = pd.read_csv(tc)
    except Exception as exc:  # noqa: BLE001 - any parse failure of the CSV is a broken plan
        raise PlanMismatch(f"{tc} cannot be read as CSV: {exc}") from None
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
    ddq_cols = [f"ddq{i}" for i in range(1, n + 1)]
    has_ddq = all(c in cols for c in ddq_cols)
    arr = _numeric_columns(df, need + (ddq_cols if has_ddq else []), tc)
    n_trajectory = len(arr)
    braking = _braking_samples(directory, raw, where, need + (ddq_cols if has_ddq else []), arr[:, 0])
    if braking is not None:
        arr = np.vstack([arr, braking])
    col = {c: arr[:, i] for i, c in enumerate(need + (ddq_cols if has_ddq else []))}

    def block(names):
        return np.column_stack([col[c] for c in names])

    t = col["t"]
    if len(t) < 3:
        raise PlanMismatch(f"{tc}: the trajectory needs at least 3 samples, has {len(t)}")
    back = np.nonzero(np.diff(t) <= 0)[0]
    if back.size:
        k = int(back[0]) + 1
        raise PlanMismatch(f"{tc}: time column t must be increasing: line {k + 2} has t = {t[k]:.9g} s after "
                           f"t = {t[k - 1]:.9g} s")
    if abs(t[0]) > 1e-9:
        raise PlanMismatch(f"{tc}: the trajectory must start at t = 0 (starts at {t[0]})")
    _check_sample_rate(t, raw, tc, pj, controller_step)
    q_cols, dq_cols = [f"q{i}" for i in range(1, n + 1)], [f"dq{i}" for i in range(1, n + 1)]
    ddq = block(ddq_cols) if has_ddq else np.gradient(block(dq_cols), t, axis=0)

    model = _first(raw, "plant.model", "plant_name", "model", "plant", where=where)
    if isinstance(model, dict):
        model = _first(model, "model", "name", where=where + " plant")
    if not isinstance(model, str) or not model:
        raise PlanMismatch(f"{where}: the plant model must be a Modelica class name (a string), got {_show(model)}")
    params_key, params = _lookup(raw, "plant.parameters_used", "parameters", "plant.parameters", "plant.parameter_overrides")
    params_key = params_key or "plant.parameters_used"
    params = {} if params is None else params
    if not isinstance(params, dict):
        raise PlanMismatch(f"{where}: {params_key} must be an object name -> value, got {_show(params)}")
    params = {k: _number(v, where, f'{params_key}["{k}"]') for k, v in params.items()}
    rel = _first(raw, "release", where=where, required=False, default={}) or {}
    t_key, release_time = _lookup(raw, "release.t_e", "release_time", "release.t", "timing.t_e")
    if t_key is None:
        t_key, release_time = "release.t_e", float(t[-1])
    release_time = _number(release_time, where, t_key)
    # the 1 kHz samples may stop just short of the release instant (at most one sample)
    if not release_time > t[0]:
        raise PlanMismatch(f"{where}: {t_key} = {release_time:g} s must be after the trajectory's start (t = 0)")
    t_traj = t[:n_trajectory]
    if release_time > t_traj[-1] + 1.0001 * (t_traj[-1] - t_traj[-2]):
        raise PlanMismatch(f"{tc} ends at t = {t_traj[-1]:g} s ({len(t_traj)} samples), before the release time "
                           f"{t_key} = {release_time:g} s of {pj}: cut short? (the planner's trajectory runs to "
                           f"the release, within one sample of it)")
    psi = _number(_first(raw, "release.psi", "psi", where=where), where, "release.psi")
    theta_key, theta_e = _lookup(raw, "release.theta_e", "theta_e")
    theta_e = float("nan") if theta_key is None else _number(theta_e, where, theta_key)
    planned = _first(raw, "distance.planned", "planned_distance", "planned_distance_m", where=where)
    if not _is_number(planned) or not math.isfinite(planned) or not planned > 0:
        # the co-simulated distance is compared relative to it
        raise PlanMismatch(f"{where}: the planned distance must be a positive number, got {_show(planned)}")
    planned = float(planned)
    ee = []
    for k in ("x", "z", "xd", "zd"):
        key, value = _lookup(rel, k, f"{k}_e")
        if key is None:
            raise PlanMismatch(f"{where}: field release.{k} / release.{k}_e is missing")
        ee.append(_number(value, where, f"release.{key}"))
    ee = np.array(ee)
    q_e = _vec(_first(rel, "q_e", "q", where=where + " release"), n, where, "release.q_e", scalar_ok=False)
    dq_e = _vec(_first(rel, "qd_e", "dq_e", "qd", where=where + " release"), n, where, "release.qd_e", scalar_ok=False)
    plan = Plan(
        directory=directory, model=model, parameters=params, t=t,
        q=block(q_cols), dq=block(dq_cols), ddq=ddq,
        motor_q=block([f"delta{j}" for j in motors]) if motors else np.zeros((len(t), 0)),
        motor_dq=block([f"ddelta{j}" for j in motors]) if motors else np.zeros((len(t), 0)),
        tau=block([f"tau{i}" for i in range(1, n + 1)]),
        release_time=release_time, release_q=q_e, release_dq=dq_e, release_ee=ee, psi=psi,
        theta_e=theta_e, planned_distance=planned,
        limits=_limits(raw, n, len(motors), where), raw=raw, parameters_field=params_key,
    )
    plan.payload = _payload(rel.get("payload"), where)
    g_key, g = _lookup(rel, "g")
    plan.g = None if g_key is None else _number(g, where, f"release.{g_key}", positive=True)
    plan.files_checked = files_checked
    if "segment" in cols:
        plan.swing = np.r_[df["segment"].to_numpy() == "swing", np.zeros(len(t) - n_trajectory, bool)]
    plan.pitch_samples = n_trajectory
    if braking is not None:
        plan.braking_end = float(t[-1])
    if plant is not None:
        check_against_plant(plan, plant, parameters_set, cosim_config)   # before the kinematics: an unknown parameter is named
    _check_seal(raw, where)     # last of the plan's own checks: an edit that a check above names is named by it
    if math.isnan(plan.theta_e) and plant is not None:
        plan.theta_e = float(ChainKinematics(plant, params).theta(q_e[None, :], psi)[0])
    if plan.g is None and plant is not None:
        # a plan not written by the planner (which writes release.g, its [plant] gravity_parameter's value): the
        # plant's parameter g, if it has one; the ball had flown at a typed 9.81 where it had none
        if "g" not in plant.parameter_names:
            raise PlanMismatch(f"{where}: release.g, the gravity of the ball's flight (eq. (2)), is missing, and plant "
                               f"{plant.name} has no parameter g to take it from")
        plan.g = float(plant.parameter_vector(params)[plant.parameter_names.index("g")])
    return plan


class ChainKinematics:
    """The chain's tool point and joints at a plan's parameter values, from the plant's own outputs x, z
    (model/kinematics.py, as the planner's): no link length or name is read here. q: link angles q1..qn, one row
    per sample (the plan's and the FMU's order, the plant's)."""

    def __init__(self, plant, params: dict):
        from model.kinematics import KinematicsError, chain_points, link_positions, tool_point

        try:
            self.links = link_positions(plant)
            self._tool, self._points = tool_point(plant), chain_points(plant)
        except KinematicsError as exc:
            raise PlanMismatch(str(exc)) from None
        self._p = plant.parameter_vector(params)

    def tool(self, q: np.ndarray) -> np.ndarray:
        """(N, 2): x, z of the ball holder at each row of q (eq. (15))."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if q.shape[0] == 1:     # once per tick with [run] release = "theta" (payload_release.py): no map to build
            return np.array(self._tool(q[0], self._p)).T
        return np.array(self._tool.map(q.shape[0])(q.T, self._p)).T

    def theta(self, q: np.ndarray, psi: float) -> np.ndarray:
        """(N,): theta = x cos(psi) + z sin(psi), the ball position projected on the release direction: eq. (16)
        with z measured from the floor, as the planner's theta (plan.json theta_e; planner/stage2.py)."""
        xz = self.tool(q)
        return xz[:, 0] * math.cos(psi) + xz[:, 1] * math.sin(psi)

    def points(self, q: np.ndarray) -> np.ndarray:
        """(n + 1, 2): the joints 1..n and the tool point at one configuration q (Fig. 3)."""
        return np.array(self._points(np.asarray(q, dtype=float), self._p)).T

    def all_points(self, q: np.ndarray) -> np.ndarray:
        """(N, n + 1, 2): the joints 1..n and the tool point (x, z) at each row of q."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        xz = np.array(self._points.map(q.shape[0])(q.T, self._p))      # (2, (n + 1) * N), point-major per sample
        return xz.T.reshape(q.shape[0], len(self.links) + 1, 2)

    def heights(self, q: np.ndarray) -> np.ndarray:
        """(N, n): the heights of the joints 2..n and of the tool point at each row of q, the points that the
        planner holds above z_min (joint 1 is the base's, fixed)."""
        return self.all_points(q)[:, 1:, 1]

    def height_names(self) -> list[str]:
        return [f"joint {j}" for j in range(2, len(self.links) + 1)] + ["ball holder"]


def _payload(raw, where: str) -> dict | None:
    """plan.json release.payload: null/absent (nothing leaves the arm; plans before it), or the plant parameter of
    the mass that leaves at the release and its value before (the planner's [plant] payload_parameter)."""
    if raw is None:
        return None
    if not isinstance(raw, dict) or not isinstance(raw.get("parameter"), str) or not raw["parameter"]:
        raise PlanMismatch(f"{where}: release.payload must be null or an object {{\"parameter\": name of a plant "
                           f"parameter, \"mass\": kg}}, got {_show(raw)}")
    mass = _number(raw.get("mass"), where, "release.payload.mass")
    if mass < 0:
        raise PlanMismatch(f"{where}: release.payload.mass must be >= 0 kg, got {mass:g}")
    return {"parameter": raw["parameter"], "mass": mass}


def check_against_plant(plan: Plan, plant, parameters_set=(), cosim_config=None) -> None:
    """The plan must be for this plant: same model, known parameter names, same number of joints and motors, and
    (`_check_planned_plant`) the plant it was planned for, but for the parameters in `parameters_set`."""
    where = str(plan.directory / "plan.json")
    if plan.model != plant.name:
        raise PlanMismatch(f"{where}: the plan is for model '{plan.model}', the plant is '{plant.name}' (the "
                           f"co-simulation config's [plant] model): co-simulate it with a config whose [plant] model "
                           f"is {plan.model}, or plan again for {plant.name}")
    unknown = sorted(set(plan.parameters) - set(plant.parameter_names))
    if unknown:
        raise PlanMismatch(f"{where}: parameters {unknown} are not parameters of {plant.name}")
    if plan.payload is not None and plan.payload["parameter"] not in plant.parameter_names:
        raise PlanMismatch(f"{where}: release.payload.parameter '{plan.payload['parameter']}' is not a parameter of "
                           f"{plant.name}")
    bad = plant.out_of_range(plan.parameters)
    if bad:
        # a negative or NaN Ks is not a plant: the FMU would take it, the controller's model refused it mid-setup
        raise PlanMismatch(f"{where}: {plan.parameters_field}: {'; '.join(bad)} (the declarations in {plant.name}'s "
                           f"Modelica source)")
    if plan.n_joints != len(plant.input_names):
        raise PlanMismatch(f"{where}: the plan has {plan.n_joints} joints, {plant.name} has {len(plant.input_names)} inputs")
    n_motor = len(plant.positions) - plan.n_joints
    if plan.motor_q.shape[1] != n_motor:
        raise PlanMismatch(f"{where}: the plan has {plan.motor_q.shape[1]} motor columns, {plant.name} has {n_motor} elastic joints")
    _check_planned_plant(plan, plant, where, parameters_set, cosim_config)
    _check_release_against_planned_plant(plan, plant, where)


def _check_release_against_planned_plant(plan: Plan, plant, where: str) -> None:
    """The payload that leaves at the release and the ball's gravity (plan.json release.payload, release.g) are
    parameters of the plant the plan was made for: its record's values (after `_check_planned_plant`, so that a
    changed model gets its own message), or without a record the source's with the plan's parameters. A link mass
    named as the payload had been set to 0 at the release; a plan of g = 4.6 flew the ball there while the arm
    swung at 9.81."""
    record = plant_record_of(plan)
    planned = (dict(record["parameters"]) if record is not None else
               dict(zip(plant.parameter_names, map(float, plant.parameter_vector(plan.parameters)))))
    if plan.payload is not None:
        # the mass that leaves the plant at the release is the plant's (a link mass named there had been set to 0)
        name = plan.payload["parameter"]
        if name not in planned:
            raise PlanMismatch(f"{where}: release.payload.parameter '{name}' is not in the plan's plant.record")
        mass = float(planned[name])
        if not math.isclose(plan.payload["mass"], mass, rel_tol=1e-9, abs_tol=1e-12):
            raise PlanMismatch(f"{where}: release.payload.mass = {plan.payload['mass']:g} kg, but the planned plant's "
                               f"{name} = {mass:g}: the payload that leaves at the release must be that parameter")
    gravity = (plan.raw.get("plant") or {}).get("gravity_parameter") if isinstance(plan.raw.get("plant"), dict) else None
    if gravity is not None and plan.g is not None:
        # the ball flies at release.g, the arm at the plant's: one gravity (plan.json plant.gravity_parameter)
        if gravity not in planned:
            raise PlanMismatch(f"{where}: plant.gravity_parameter '{gravity}' is not a parameter of {plant.name}")
        if not math.isclose(plan.g, planned[gravity], rel_tol=1e-9):
            raise PlanMismatch(f"{where}: release.g = {plan.g:g} m/s2, but the planned plant's {gravity} = "
                               f"{planned[gravity]:g}: the ball would fly at another gravity than the arm swings in")


def plant_record_of(plan: Plan):
    """plan.json's `plant.record` (model/provenance.py), None when the plan has none."""
    section = plan.raw.get("plant")
    return section.get("record") if isinstance(section, dict) else None


def _check_planned_plant(plan: Plan, plant, where: str, parameters_set=(), cosim_config=None) -> None:
    """plan.json's `plant.record` (model/provenance.py) against the plant loaded now: a plan made before the
    Modelica source changed (a mass edited, an equation rewritten) is refused, not co-simulated against another
    robot. Left out: the plan's own parameters and `parameters_set`, which the run sets whatever the source
    declares. A plan without the record (another tool's, cosim/synthetic_plan.py's) is not checked."""
    record = plant_record_of(plan)
    if record is None:
        return
    try:
        problems = record_differences(plant, record, set(plan.parameters) | set(parameters_set))
    except ValueError as exc:
        raise PlanMismatch(f"{where}: plant.record {exc} (written by another version of the planner, or edited? "
                           f"Plan again: make plan)") from None
    if problems:
        raise PlanMismatch(
            f"{where}: the plan was made for another plant than model {plant.name} as {source_folder(plant)} declares it now: "
            f"{'; '.join(problems)}. Plan again for this model: {_plan_again(plan, plant, cosim_config)}; or co-simulate with the "
            f"Modelica source that the plan was made from (--modelica-dir)")


def source_make_variables(plant) -> tuple[Path, list[str]]:
    """The --modelica-dir that holds the package `plant` was read from, and the make variables that name it and
    the model (MODELICA_DIR=, MODEL=; left out where they are the Makefile's defaults), for messages that say how
    to make a plan or an FMU again."""
    import shlex

    from model import MODELICA_DIR

    folder = Path(source_folder(plant)).parent
    made = [] if folder.resolve() == MODELICA_DIR.resolve() else [f"MODELICA_DIR={shlex.quote(str(folder))}"]
    return folder, made + ([] if plant.name == "LWRPitch.LWR4PlusPitch" else [f"MODEL={plant.name}"])


def _plan_again(plan: Plan, plant, cosim_config=None) -> str:
    """The commands that plan `plan` again from the Modelica source `plant` was read from, into its own folder;
    the make command with the run's config (`cosim_config`, where it is not the Makefile's default: without it
    make co-simulated with cosim/configs/default.toml, of another model, and said to edit that)."""
    import shlex

    folder, variables = source_make_variables(plant)
    section = plan.raw.get("config")
    src = section.get("source") if isinstance(section, dict) else None
    config = shlex.quote(src) if isinstance(src, str) and src and not src.startswith("<") else "CONFIG"
    out = shlex.quote(str(plan.directory))
    make = ["make cosim", *variables, f"PLAN_CONFIG={config}", f"PLAN_DIR={out}"]
    default_cosim = Path(__file__).resolve().parent / "configs" / "default.toml"
    if cosim_config is not None and Path(cosim_config).resolve() != default_cosim:
        make.append(f"COSIM_CONFIG={shlex.quote(str(cosim_config))}")
    said = (f"python -m planner --config {config} --modelica-dir {shlex.quote(str(folder))} --out {out} (or "
            f"{' '.join(make)}, which exports the FMUs from that source too)")
    return said + ("; CONFIG: the planner config it was made with" if config == "CONFIG" else "")
