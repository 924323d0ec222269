"""Planner configuration: a TOML file (or a dict of the same shape) -> `PlannerConfig`.

Every field is checked here; a bad one raises `PlanError` naming the file and the field.
Angles in the file are in degrees (paper coordinates: q1 from the horizontal, the others
relative); they are converted to radians here. Per-joint arrays follow the link order
q1..qn of the plant; torque arrays follow the plant's inputs. See planner/configs/lwr4plus.toml
for the documented default (every field, with its unit and the source of its value); a field left out of a
config takes its value from there (`_default`), except the robot's [limits] and [plant] stiffness_parameter,
which are required, and its [plant] payload_parameter ("" if left out: nothing leaves the arm).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

from model.units import same_unit
from tomlconfig import DefaultConfig, check_fields, read_toml

from .errors import PlanError

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "lwr4plus.toml"
# the swing NLP's deterministic initial guesses: their swing durations in s, tried in this order (stage2)
SWING_GUESS_DURATIONS = (0.5, 0.8, 0.35, 1.1, 0.25)
SWING_GUESSES = len(SWING_GUESS_DURATIONS)


# the most gains the k iteration of section II.B may try (k, k k_factor, ..., k_min; planner.k_search._next_k)
MAX_K_GAINS = 40
MAX_JOINT_SPEED = 200 * math.pi     # rad/s (100 turns/s): the largest velocity limit taken
MAX_K_REFINE = 10      # [release] k_refine: bisection steps, each a k of the search
MAX_DEGREE = 60        # every Bezier degree ([vhc], [charging], [braking]): the NLPs grow with it
MAX_GRID = 1000        # every grid of check points ([vhc], [charging], [braking])


def k_iteration_length(k: float, k_min: float, k_factor: float) -> int:
    """How many gains the k iteration tries from k down to k_min (its last step clamped to k_min)."""
    if k <= k_min * (1 + 1e-12):
        return 1
    return 1 + math.ceil(math.log(k / k_min) / math.log(1 / k_factor) - 1e-9)


@dataclass
class Limits:
    q_min: list[float]          # rad, per link
    q_max: list[float]
    qd_max: list[float]         # rad/s, per link (the compliant link's own cap in `lwr` mode)
    motor_q_min: float          # rad, motor angle of the compliant joint
    motor_q_max: float
    motor_qd_max: float         # rad/s, motor of the compliant joint
    tau_max: list[float]        # N m, per input (symmetric)
    tau_rate_max: list[float]   # N m / s, per input (symmetric)
    z_min: float                # m, floor clearance of the ball holder and the moving joints along the plan

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self.__dict__.items()}


@dataclass
class PlannerConfig:
    source: str
    model: str
    stiffness_parameter: str
    gravity_parameter: str
    payload_parameter: str       # the plant parameter of the mass that leaves at the release ("" none): the braking
                                 # after the release is planned with it 0 (planner/braking.py)
    overrides: dict[str, float]
    limits: Limits
    psi: float | None            # rad, None = free
    mode: str                    # 'lwr' | 'spring'
    k: float                     # empiric gain qd_c = k * motor velocity (section II.B)
    k_min: float
    k_factor: float
    multistart: int
    multistart_other_signs: int   # stage 1 starts after the forward ones, velocities of other signs
    k_refine: int                 # spring mode: bisection steps between the plan's k and the next larger k tried
    seed: int
    clearance_time: float        # s, stage 1: z_e - zd_e * clearance_time >= z_min
    velocity_margin: float       # release target = (1 - margin) * stage-1 optimum
    limit_after_release: bool    # velocity limits also one control period after the release (stage 2)
    ks_min: float
    ks_max: float
    ks_init: float
    degree: int
    grid: int
    screen_grid: int             # intervals of the k iteration's screening swings (0, or >= grid: on grid; k_search.py)
    screen_ahead: bool           # those screens solved in a child process while the later NLPs are built (k_search.py)
    guard: float                 # acos argument kept in [-1 + guard, 1 - guard]
    alpha_min: float             # |alpha| / scale >= alpha_min
    path_margin: tuple           # relative margins of the swing's path rows: velocities, torques, torque rates
    start_acc_min: float         # m/s^2, thetadd at a turning-point start
    secondary: str               # 'effort' | 'time'
    secondary_weight: float
    ipopt_max_iter: int
    swing_starts: int
    charging_enabled: bool
    charging_speed_max: float    # m/s, thetad at the start of the swing after charging
    charging_weight: float       # w_c of (13): cost of Y_0 / Y_target against Y_e / Y_target
    onset_degree: int
    charging_degree: int
    segment_max_iter: int        # IPOPT iterations per guess of the onset/charging and chained NLPs
    charging_failed_max: int     # charging candidates whose realisation failed before no more are tried (k_search.py)
    onset_grid: int              # checkpoints of the segment before a swing from rest (onset)
    onset_first_grid: int        # the onset's first solve on this many checkpoints, onset_grid if it is over
                                 # (0, or >= onset_grid: on onset_grid at once; realise.realise)
    onset_rate_margin: float     # the onset's torque rates within (1 - margin) x their limits
    charging_grid: int           # the same before a charging swing (eq. (14))
    charging_screen_grid: int    # checkpoints of the relaxation solved first for a charging segment (0: none)
    charging_screen_max_iter: int  # IPOPT iterations per guess of that relaxation
    onset_duration_min: float
    onset_duration_max: float
    braking_enabled: bool        # plan the segment after the release, to rest (planner/braking.py)
    braking_required: bool       # no braking found: the plan fails (true) or is written, saying so (false)
    braking_degree: int
    braking_grid: int
    braking_duration_min: float
    braking_duration_max: float
    sample_rate: float
    verify_rounds: int           # verify-and-tighten rounds at the sample rate (realise.py)
    braking_release_horizons: tuple = ()   # s, tried in turn when no braking is found (realise.brakeable_release)
    # not a TOML field: the horizon of stage 2's after-release velocity row for the plan being made (0: one
    # control period; stage2.after_release_horizon), set by realise.brakeable_release from the one above
    release_horizon: float = 0.0
    raw: dict = field(repr=False, default_factory=dict)


_DEFAULTS = DefaultConfig(DEFAULT_CONFIG)


def _default(section: str, key: str):
    """The value of a field that a config leaves out: the default config's (DEFAULT_CONFIG, which documents
    each field and its source), so that the numbers live in one place. [limits] and [plant]
    stiffness_parameter describe the robot and are required instead (z_min: 0 if left out), and so does
    [plant] payload_parameter ("" if left out: nothing leaves the arm)."""
    return _DEFAULTS.value(section, key)


# the fields that describe the robot, which no default fills (`_default`)
REQUIRED_FIELDS = (("plant", "stiffness_parameter"), ("limits", "q_min_deg"), ("limits", "q_max_deg"),
                   ("limits", "qd_max_deg_s"), ("limits", "motor_q_min_deg"), ("limits", "motor_q_max_deg"),
                   ("limits", "motor_qd_max_deg_s"), ("limits", "tau_max"), ("limits", "tau_rate_max"))


def _check_required(raw: dict, src: str) -> None:
    """Every required field left out, named in one message (one at a time, a config of a few lines took a run
    per field)."""
    missing = [(s, k) for s, k in REQUIRED_FIELDS if not isinstance(raw.get(s), dict) or k not in raw[s]]
    if not missing:
        return
    said = " and ".join(f"{', '.join(repr(k) for s2, k in missing if s2 == s)} of [{s}]"
                        for s in dict.fromkeys(s for s, _ in missing))
    one = len(missing) == 1
    raise PlanError(f"{src}: missing field{'' if one else 's'} {said}: {'it describes' if one else 'they describe'} the "
                    f"robot, so no default fills {'it' if one else 'them'}; {DEFAULT_CONFIG} has the LWR4+'s, to copy "
                    "and edit")


def _get(d: dict, key: str, where: str, kind, default=None):
    """`d[key]` checked to be of `kind`, or `default` if it is left out (the REQUIRED_FIELDS are there:
    _check_required)."""
    if key not in d:
        return default
    val = d[key]
    if kind is float and isinstance(val, int) and not isinstance(val, bool):
        val = float(val)
    if kind is list:
        if not isinstance(val, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in val):
            raise PlanError(f"{where}: field '{key}' must be a list of numbers, got {val!r}")
        # TOML has inf and nan: an inf limit overflowed in the degree conversion, a nan one reached IPOPT
        if not all(math.isfinite(x) for x in val):
            raise PlanError(f"{where}: every entry of '{key}' must be finite, got {val!r}")
        return [float(x) for x in val]
    if not isinstance(val, kind) or (kind in (int, float) and isinstance(val, bool)):
        one = " (one number, not a list)" if kind in (int, float) and isinstance(val, list) else ""
        raise PlanError(f"{where}: field '{key}' must be {kind.__name__}{one}, got {val!r}")
    if kind is float and not math.isfinite(val):
        raise PlanError(f"{where}: field '{key}' must be finite, got {val!r}")
    return val


def load_config(cfg: str | Path | dict | None) -> PlannerConfig:
    """Read and validate a planner config (path to TOML, or an already parsed dict)."""
    if cfg is None:
        cfg = DEFAULT_CONFIG
    if isinstance(cfg, dict):
        raw, src = copy.deepcopy(cfg), "<dict config>"
    elif isinstance(cfg, (str, Path)):
        src = str(cfg)
        raw = read_toml(cfg, PlanError)
    else:       # plan([1]) raised a TypeError from deep inside
        raise PlanError(f"a planner config is a TOML file's path or a dict of its sections, got {type(cfg).__name__} "
                        f"{cfg!r:.60}")
    known = {"plant", "limits", "release", "stiffness", "vhc", "charging", "braking", "output"}
    check_fields(raw, known, src, PlanError, kind="section")
    for sec in sorted(known & set(raw)):
        # a misspelt field would silently take its default: the fields are the default config's
        check_fields(raw[sec], _DEFAULTS.fields(sec), f"{src} [{sec}]", PlanError, DEFAULT_CONFIG.name)
    _check_required(raw, src)
    pl = raw.get("plant", {})
    lim = raw.get("limits", {})
    rel = raw.get("release", {})
    w = lambda s: f"{src} [{s}]"  # noqa: E731

    def _field(section: str, key: str, kind):
        """A field that a config may leave out, which then takes the default config's value (`_default`)."""
        return _get(raw.get(section, {}), key, w(section), kind, _default(section, key))

    deg = math.pi / 180
    overrides = pl.get("overrides", {})
    if not isinstance(overrides, dict):
        raise PlanError(f"{w('plant')}: 'overrides' must be a table of parameter = number")
    for name, v in overrides.items():
        # a bool is an int in Python (true read as 1.0); an inf passes the declared min= of a mass and failed
        # later, blamed on [limits] tau_max (the held-pose check)
        if isinstance(v, dict):
            raise PlanError(f"{w('plant')}: override '{name}' must be a number, got the table {v!r} (a dotted "
                            f"parameter name is quoted: \"{name}.{next(iter(v), '')}\" = ...)")
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise PlanError(f"{w('plant')}: override '{name}' must be a number, got {v!r}")
        if not math.isfinite(v):
            raise PlanError(f"{w('plant')}: override '{name}' must be finite, got {v!r}")
    limits = _limits(lim, w("limits"))
    psi_raw = rel.get("psi_deg", "free")
    if psi_raw == "free":
        psi = None
    elif isinstance(psi_raw, (int, float)) and not isinstance(psi_raw, bool) and -90 < psi_raw < 90:
        psi = float(psi_raw) * deg
    else:
        raise PlanError(f"{w('release')}: psi_deg must be \"free\" or a number in (-90, 90), got {psi_raw!r}")
    mode = _field("release", "compliant_mode", str)
    if mode not in ("lwr", "spring"):
        raise PlanError(f"{w('release')}: compliant_mode must be 'lwr' or 'spring', got {mode!r}")
    secondary = _field("vhc", "secondary", str)
    if secondary not in ("effort", "time"):
        raise PlanError(f"{w('vhc')}: secondary must be 'effort' or 'time', got {secondary!r}")
    c = PlannerConfig(
        source=src,
        model=_field("plant", "model", str),
        stiffness_parameter=_get(pl, "stiffness_parameter", w("plant"), str),
        gravity_parameter=_field("plant", "gravity_parameter", str),
        # not from the default config: another plant need not have its payload parameter
        payload_parameter=_get(pl, "payload_parameter", w("plant"), str, default=""),
        overrides={k: float(v) for k, v in overrides.items()},
        limits=limits,
        psi=psi,
        mode=mode,
        k=_field("release", "k", float),
        k_min=_field("release", "k_min", float),
        k_factor=_field("release", "k_factor", float),
        multistart=_field("release", "multistart", int),
        multistart_other_signs=_field("release", "multistart_other_signs", int),
        k_refine=_field("release", "k_refine", int),
        seed=_field("release", "seed", int),
        velocity_margin=_field("release", "velocity_margin", float),
        limit_after_release=_field("release", "limit_after_release", bool),
        clearance_time=_field("release", "clearance_time", float),
        ks_min=_field("stiffness", "ks_min", float),
        ks_max=_field("stiffness", "ks_max", float),
        ks_init=_field("stiffness", "ks_init", float),
        degree=_field("vhc", "degree", int),
        grid=_field("vhc", "grid", int),
        screen_grid=_field("vhc", "screen_grid", int),
        screen_ahead=_field("vhc", "screen_ahead", bool),
        guard=_field("vhc", "acos_guard", float),
        alpha_min=_field("vhc", "alpha_min", float),
        path_margin=tuple(_field("vhc", "path_margin", list)),
        start_acc_min=_field("vhc", "start_acceleration_min", float),
        secondary=secondary,
        secondary_weight=_field("vhc", "secondary_weight", float),
        ipopt_max_iter=_field("vhc", "ipopt_max_iter", int),
        swing_starts=_field("vhc", "starts", int),
        charging_enabled=_field("charging", "enabled", bool),
        charging_speed_max=_field("charging", "speed_max", float),
        charging_weight=_field("charging", "weight", float),
        onset_degree=_field("charging", "degree", int),
        charging_degree=_field("charging", "charging_degree", int),
        segment_max_iter=_field("charging", "ipopt_max_iter", int),
        charging_failed_max=_field("charging", "failed_max", int),
        onset_grid=_field("charging", "grid", int),
        onset_first_grid=_field("charging", "first_grid", int),
        onset_rate_margin=_field("charging", "onset_rate_margin", float),
        charging_grid=_field("charging", "charging_grid", int),
        charging_screen_grid=_field("charging", "screen_grid", int),
        charging_screen_max_iter=_field("charging", "screen_max_iter", int),
        onset_duration_min=_field("charging", "duration_min", float),
        onset_duration_max=_field("charging", "duration_max", float),
        braking_enabled=_field("braking", "enabled", bool),
        braking_required=_field("braking", "required", bool),
        braking_degree=_field("braking", "degree", int),
        braking_grid=_field("braking", "grid", int),
        braking_duration_min=_field("braking", "duration_min", float),
        braking_duration_max=_field("braking", "duration_max", float),
        braking_release_horizons=tuple(_field("braking", "release_horizons", list)),
        sample_rate=_field("output", "sample_rate", float),
        verify_rounds=_field("output", "verify_rounds", int),
        raw=raw,
    )
    _check_ranges(c, w)
    return c


class PlannerWarning(UserWarning):
    """A config that plans, but likely not as meant: warned by `planner.plan()`; the CLI prints it as
    "planner: warning: ..."."""


class UnitWarning(PlannerWarning):
    """A config field whose numbers look like another unit than the field's (`unit_warnings`): warned by
    `planner.plan()` (the CLI prints it itself, before it plans, and silences this one)."""


class PayloadWarning(PlannerWarning):
    """A payload of the plant that stays in the arm after the release because the config names none
    (`payload_warnings`)."""


def payload_warnings(cfg: "PlannerConfig", plant) -> list[str]:
    """[plant] payload_parameter left out ("": nothing leaves the arm) where the plant has the default config's
    payload parameter (the chain's m_tip) at a mass > 0: that ball then stays in the arm through the braking and
    the co-simulation, without a word (a model of one's own whose ball has another name cannot be told apart)."""
    name = _DEFAULTS.value("plant", "payload_parameter")
    if "payload_parameter" in (cfg.raw.get("plant") or {}) or name not in plant.parameter_names:
        return []
    mass = float(plant.parameter_vector(cfg.overrides)[plant.parameter_names.index(name)])
    if not mass > 0:
        return []
    return [f"{cfg.source} [plant] payload_parameter is left out, so nothing leaves the arm at the release, but "
            f"{plant.name}'s {name} = {mass:g} kg (the default config's payload): it stays in the arm through the "
            f"braking and the co-simulation. Set payload_parameter = \"{name}\" if it is the ball, or \"\" to keep it "
            f"(and this warning goes)"]


def unit_warnings(cfg: PlannerConfig) -> list[str]:
    """[limits] fields of degrees whose every entry is within 2 pi: radians, most likely (the positions' ranges
    then at most 12.6 deg wide, the velocities at most 6.3 deg/s). Planned as they are, they gave an error of the
    acos guard of eq. (16), or a plan at 2 deg/s that looked fine; a warning, since such limits can be meant."""
    lim, two_pi = cfg.limits, 2 * math.pi
    fields = (("q_min_deg and q_max_deg", lim.q_min + lim.q_max, "deg"), ("qd_max_deg_s", lim.qd_max, "deg/s"),
              ("motor_q_min_deg and motor_q_max_deg", [lim.motor_q_min, lim.motor_q_max], "deg"),
              ("motor_qd_max_deg_s", [lim.motor_qd_max], "deg/s"))
    notes = []
    for name, radians, unit in fields:
        written = [round(math.degrees(x), 6) for x in radians]      # the file's own numbers
        if all(abs(x) < two_pi for x in written):
            notes.append(f"{cfg.source} [limits] {name} {written}: every entry is within 2 pi ({two_pi:.2f}), as if "
                         f"in radians; these fields are in {unit}")
    return notes


def _limits(lim: dict, where: str) -> Limits:
    """[limits] (degrees in the file, radians here), with its lengths, ranges and signs checked: an empty range or
    a limit <= 0 is an infeasible limit, named."""
    deg = math.pi / 180
    limits = Limits(
        q_min=[x * deg for x in _get(lim, "q_min_deg", where, list)],
        q_max=[x * deg for x in _get(lim, "q_max_deg", where, list)],
        qd_max=[x * deg for x in _get(lim, "qd_max_deg_s", where, list)],
        motor_q_min=_get(lim, "motor_q_min_deg", where, float) * deg,
        motor_q_max=_get(lim, "motor_q_max_deg", where, float) * deg,
        motor_qd_max=_get(lim, "motor_qd_max_deg_s", where, float) * deg,
        tau_max=_get(lim, "tau_max", where, list),
        tau_rate_max=_get(lim, "tau_rate_max", where, list),
        z_min=_get(lim, "z_min", where, float, 0.0),
    )
    n = len(limits.q_min)
    for name, key in (("q_max", "q_max_deg"), ("qd_max", "qd_max_deg_s")):
        if len(getattr(limits, name)) != n:
            raise PlanError(f"{where}: {key} has {len(getattr(limits, name))} entries and q_min_deg {n}: each has one "
                            "entry per joint of the model")
    for i in range(n):
        if not limits.q_min[i] < limits.q_max[i]:
            raise PlanError(f"{where}: q_min_deg[{i}] >= q_max_deg[{i}] (joint {i + 1}: empty position range, infeasible "
                            "limits)")
    if limits.motor_q_min >= limits.motor_q_max:
        raise PlanError(f"{where}: motor_q_min_deg >= motor_q_max_deg (infeasible limits)")
    for name, field_name, scale in (("qd_max", "qd_max_deg_s", 180 / math.pi), ("tau_max", "tau_max", 1.0),
                                    ("tau_rate_max", "tau_rate_max", 1.0)):
        if any(x <= 0 for x in getattr(limits, name)):
            raise PlanError(f"{where}: every entry of '{field_name}' must be > 0 (infeasible limits), got "
                            f"{[round(x * scale, 9) for x in getattr(limits, name)]}")
    if limits.motor_qd_max <= 0:
        raise PlanError(f"{where}: motor_qd_max_deg_s must be > 0 (infeasible limits)")
    fast = [f"qd_max_deg_s[{i}] (joint {i + 1}) = {x / deg:g}" for i, x in enumerate(limits.qd_max)
            if x > MAX_JOINT_SPEED]
    fast += [f"motor_qd_max_deg_s = {limits.motor_qd_max / deg:g}"] if limits.motor_qd_max > MAX_JOINT_SPEED else []
    if fast:
        # no joint's (the LWR4+'s are 110-184 deg/s); 1e300 deg/s is no bound for IPOPT, whose iterates then
        # diverged in stage 1, reported as "no feasible release state"
        raise PlanError(f"{where}: {', '.join(fast)} deg/s: a velocity limit must be <= "
                        f"{MAX_JOINT_SPEED / deg:g} deg/s (100 turns per second)")
    if len(limits.tau_max) != len(limits.tau_rate_max):
        raise PlanError(f"{where}: tau_max has {len(limits.tau_max)} entries and tau_rate_max {len(limits.tau_rate_max)}: "
                        "each has one entry per input (torque) of the model")
    return limits


def _check_ranges(c: PlannerConfig, w) -> None:
    """The ranges of the fields of `c` and their relations (k_min <= k, ks_min <= ks_init <= ks_max, sizes of
    the NLPs, ...): a PlanError naming the section and field. `w(section)` is the section's name in the file."""
    if c.k <= 0 or c.k_min <= 0 or c.k_min > c.k or not 0 < c.k_factor < 1:
        raise PlanError(f"{w('release')}: need 0 < k_min <= k and 0 < k_factor < 1 (got k={c.k}, k_min={c.k_min}, k_factor={c.k_factor})")
    gains = k_iteration_length(c.k, c.k_min, c.k_factor)
    if gains > MAX_K_GAINS:
        # each gain costs a stage 1 and a stage 2 (seconds to a minute): k = 1e300 ran for hours
        raise PlanError(f"{w('release')}: the k iteration from k = {c.k:g} down to k_min = {c.k_min:g} by k_factor = "
                        f"{c.k_factor:g} would try {gains:.3g} gains, more than {MAX_K_GAINS} (the default tries 4: "
                        f"k = 1.5, 1.275, 1.084, 1); a smaller k, a larger k_min or a smaller k_factor")
    if not 0 < c.ks_min <= c.ks_init <= c.ks_max:
        raise PlanError(f"{w('stiffness')}: need 0 < ks_min <= ks_init <= ks_max (got ks_min={c.ks_min}, "
                        f"ks_init={c.ks_init}, ks_max={c.ks_max})")
    if c.stiffness_parameter in c.overrides:
        # stage 2 optimises Ks, so an override of it was ignored by the plan, yet written to plan.json's
        # parameters_used, from which the co-simulation then ran another plant than the one planned
        raise PlanError(f"{w('plant')}: override '{c.stiffness_parameter}' is the stiffness parameter "
                        f"([plant] stiffness_parameter), which the planner optimises within [stiffness] "
                        f"ks_min..ks_max ({c.ks_min:g}..{c.ks_max:g} N m/rad); to fix Ks, set ks_min = ks_max "
                        f"(and ks_init) to its value instead")
    if c.degree < 3 or c.grid < 4:
        raise PlanError(f"{w('vhc')}: degree must be >= 3 and grid >= 4 (got degree={c.degree}, grid={c.grid})")
    if c.screen_grid != 0 and c.screen_grid < 4:
        raise PlanError(f"{w('vhc')}: screen_grid must be 0 (screening swings on grid) or >= 4 (got {c.screen_grid})")
    if c.onset_degree < 9 or c.charging_degree < 9:
        raise PlanError(f"{w('charging')}: degree and charging_degree must be >= 9 (5 start + 3 end conditions per link, "
                        f"eq. (14) junction; got {c.onset_degree}, {c.charging_degree})")
    if c.onset_grid < 4 or c.charging_grid < 4:
        raise PlanError(f"{w('charging')}: grid and charging_grid must be >= 4 (got {c.onset_grid}, {c.charging_grid})")
    if c.onset_first_grid != 0 and c.onset_first_grid < 4:
        raise PlanError(f"{w('charging')}: first_grid must be 0 (the onset on grid at once) or >= 4 "
                        f"(got {c.onset_first_grid})")
    if c.charging_screen_grid != 0 and not 4 <= c.charging_screen_grid < c.charging_grid:
        raise PlanError(f"{w('charging')}: screen_grid must be 0 (no screening) or in [4, charging_grid) "
                        f"(got {c.charging_screen_grid}, charging_grid {c.charging_grid})")
    if not 0 <= c.onset_rate_margin < 0.5:
        raise PlanError(f"{w('charging')}: onset_rate_margin must be in [0, 0.5) (got {c.onset_rate_margin})")
    if c.charging_failed_max < 1:
        raise PlanError(f"{w('charging')}: failed_max must be >= 1 (got {c.charging_failed_max})")
    if c.segment_max_iter < 1 or c.ipopt_max_iter < 1:
        raise PlanError(f"{w('charging')}/[vhc]: ipopt_max_iter must be >= 1")
    if c.charging_screen_max_iter < 1:
        raise PlanError(f"{w('charging')}: screen_max_iter must be >= 1 (got {c.charging_screen_max_iter})")
    if c.multistart < 1 or c.swing_starts < 1:
        raise PlanError(f"{w('release')}/[vhc]: multistart and starts must be >= 1")
    if c.swing_starts > SWING_GUESSES:
        # stage2._initial_guesses has that many guess durations: more starts were silently cut to them
        raise PlanError(f"{w('vhc')}: starts must be <= {SWING_GUESSES} (the swing NLP's deterministic initial "
                        f"guesses; got {c.swing_starts})")
    if c.multistart_other_signs < 0:
        raise PlanError(f"{w('release')}: multistart_other_signs must be >= 0 (got {c.multistart_other_signs})")
    if not 0 <= c.k_refine <= MAX_K_REFINE:
        # each step costs a k of the search (30-45 s on the spring plan); 10 steps narrow the k interval 1000-fold
        raise PlanError(f"{w('release')}: k_refine must be >= 0 and <= {MAX_K_REFINE} (got {c.k_refine})")
    if c.seed < 0:
        # numpy's default_rng refuses a negative seed (a traceback in stage 1 before)
        raise PlanError(f"{w('release')}: seed must be >= 0 (got {c.seed})")
    if not 0 <= c.guard < 1:
        # stage 1 bounds the acos argument of eq. (16) by [-1 + guard, 1 - guard] and stage 2 divides it by
        # 1 - guard: guard >= 1 is an empty range, a negative one lets the argument leave [-1, 1] (acos NaN)
        raise PlanError(f"{w('vhc')}: acos_guard must be in [0, 1) (the acos argument of eq. (16) is kept in "
                        f"[-1 + guard, 1 - guard]), got {c.guard:g}")
    if not 0 < c.alpha_min < 1:
        # |alpha| is compared relative to its scale |B^T M| |P1|, a cosine of at most 1: alpha_min >= 1 leaves no
        # swing, 0 divides by zero, a negative one turns the row around (-1: 40 s, then stage 2 failed)
        raise PlanError(f"{w('vhc')}: alpha_min must be in (0, 1) (|alpha| of eq. (8a) relative to its scale, "
                        f"at most 1), got {c.alpha_min:g}")
    if not c.start_acc_min > 0:
        # thetadd at a swing from rest: at 0 or below the start may be an equilibrium and the swing never starts
        raise PlanError(f"{w('vhc')}: start_acceleration_min must be > 0 m/s^2, got {c.start_acc_min:g}")
    if not 0 <= c.secondary_weight < 1:
        # a judgment: the secondary term (effort in [0, 1] within the limits, or the swing time in s) only orders
        # swings of the same pitch; at weight >= 1 it weighs as much as the pitch term Y_e / Y_target itself
        raise PlanError(f"{w('vhc')}: secondary_weight must be in [0, 1) (the pitch term Y_e/Y_target is at most "
                        f"1), got {c.secondary_weight:g}")
    if not c.charging_speed_max > 0:
        # its square bounds thetad_0^2 (a negative one read as its opposite); 0 made a charging swing that
        # the search takes for a swing from rest (enabled = false turns charging off)
        raise PlanError(f"{w('charging')}: speed_max must be > 0 m/s, got {c.charging_speed_max:g}")
    if not 0 < c.onset_duration_min <= c.onset_duration_max:
        # the segment's duration is a variable bounded by them (min > max: IPOPT's "LBX > UBX" traceback);
        # a zero duration is no segment
        raise PlanError(f"{w('charging')}: need 0 < duration_min <= duration_max (got duration_min="
                        f"{c.onset_duration_min:g}, duration_max={c.onset_duration_max:g})")
    if c.braking_degree < 9 or c.braking_grid < 4:
        # the same segment NLP as the onset's, run backwards (planner/braking.py)
        raise PlanError(f"{w('braking')}: degree must be >= 9 (5 end + 3 release conditions per link) and grid >= 4 "
                        f"(got degree={c.braking_degree}, grid={c.braking_grid})")
    sizes = {"[vhc] degree": c.degree, "[charging] degree": c.onset_degree,
             "[charging] charging_degree": c.charging_degree, "[braking] degree": c.braking_degree}
    grids = {"[vhc] grid": c.grid, "[vhc] screen_grid": c.screen_grid, "[charging] grid": c.onset_grid,
             "[charging] first_grid": c.onset_first_grid, "[charging] charging_grid": c.charging_grid,
             "[charging] screen_grid": c.charging_screen_grid, "[braking] grid": c.braking_grid}
    too_large = [f"{name} = {v}" for name, v in sizes.items() if v > MAX_DEGREE]
    too_large += [f"{name} = {v}" for name, v in grids.items() if v > MAX_GRID]
    if too_large:
        # the NLPs grow linearly with both (measured 2026-12-17: the swing's at grid 200 builds in 17 s and 0.7 GB,
        # a degree-60 segment in 24 s): grid = 1000000 would not fit in memory
        raise PlanError(f"{c.source}: {', '.join(too_large)} too large: every Bezier degree must be <= {MAX_DEGREE} "
                        f"and every grid <= {MAX_GRID} (the defaults: degrees 5 to 23, grids 8 to 40)")
    if not 0 < c.braking_duration_min <= c.braking_duration_max:
        raise PlanError(f"{w('braking')}: need 0 < duration_min <= duration_max (got duration_min="
                        f"{c.braking_duration_min:g}, duration_max={c.braking_duration_max:g})")
    if not all(0 < h <= 1 for h in c.braking_release_horizons):
        # a horizon of 1 s at the release asks the release acceleration of every joint to be ~0 already
        raise PlanError(f"{w('braking')}: every entry of release_horizons must be in (0, 1] s, got "
                        f"{list(c.braking_release_horizons)}")
    if not 0 <= c.clearance_time < 1:
        raise PlanError(f"{w('release')}: clearance_time must be in [0, 1) s")
    if not 0 < c.charging_weight < 1:
        raise PlanError(f"{w('charging')}: weight must be in (0, 1): charging pays only where dY_e/dY_0 > weight "
                        f"(got {c.charging_weight})")
    if not 10.0 <= c.sample_rate <= 1e5:
        # the FRI's cycle is 1-100 ms; the 1 kHz check and the tick after the release use 1 / sample_rate
        raise PlanError(f"{w('output')}: sample_rate must be in [10, 100000] Hz (FRI cycles are 1-100 ms), "
                        f"got {c.sample_rate:g}")
    if c.verify_rounds < 0:
        raise PlanError(f"{w('output')}: verify_rounds must be >= 0")
    if not 0 <= c.velocity_margin < 0.2:
        raise PlanError(f"{w('release')}: velocity_margin must be in [0, 0.2)")
    if len(c.path_margin) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 <= x < 0.1
                                          for x in c.path_margin):
        raise PlanError(f"{w('vhc')}: path_margin must be three numbers in [0, 0.1) (velocities, torques, torque "
                        f"rates), got {list(c.path_margin)!r}")


def check_against_plant(cfg: PlannerConfig, dyn) -> None:
    """Array lengths must match the plant's links and inputs."""
    n, nu = len(dyn.link_names), dyn.nu
    if len(cfg.limits.q_min) != n:
        raise PlanError(f"{cfg.source} [limits]: q_min_deg has {len(cfg.limits.q_min)} entries but {cfg.model} has {n} links {dyn.link_names}")
    if len(cfg.limits.tau_max) != nu:
        raise PlanError(f"{cfg.source} [limits]: tau_max has {len(cfg.limits.tau_max)} entries but {cfg.model} has inputs {dyn.plant.input_names}")
    accel = [v.name for v in dyn.plant.parameters if same_unit(v.unit, "m/s2")]
    if cfg.gravity_parameter not in dyn.plant.parameter_names:
        raise PlanError(f"{cfg.source} [plant]: gravity_parameter '{cfg.gravity_parameter}' is not a parameter of "
                        f"{cfg.model} (" + (f"its parameters in m/s2: {', '.join(accel)}" if accel else
                                            f"its parameters: {', '.join(dyn.plant.parameter_names)}") + ")")
    # each role by its unit: a link mass named as g had planned a 3.43 m pitch at g = 4.6 (and the co-simulation,
    # whose arm ran at 9.81, confirmed it), a mass named as the stiffness a 200 kg upper arm "at Ks = 200 N m/rad"
    by_name = {v.name: v for v in dyn.plant.parameters}
    for field_name, name, unit, what in (("gravity_parameter", cfg.gravity_parameter, "m/s2", "gravity"),
                                         ("stiffness_parameter", cfg.stiffness_parameter, "N.m/rad",
                                          "the compliant joint's spring stiffness")):
        declared = by_name[name].unit
        if not same_unit(declared, unit):
            alike = [v.name for v in dyn.plant.parameters if same_unit(v.unit, unit)]
            raise PlanError(f"{cfg.source} [plant]: {field_name} '{name}' must be {what}, a parameter in {unit}; "
                            f"{cfg.model} declares it in {declared!r}"
                            + (f" (its parameters in {unit}: {', '.join(alike)})" if alike else ""))
    g = float(cfg.overrides.get(cfg.gravity_parameter, by_name[cfg.gravity_parameter].value))
    if not g > 0:
        raise PlanError(f"{cfg.source} [plant]: gravity {cfg.gravity_parameter} = {g:g} m/s2: eq. (1)'s ball does not "
                        "fall (the pitch distance of eq. (2) divides by g); give g > 0")
    if cfg.payload_parameter:
        payload = next((v for v in dyn.plant.parameters if v.name == cfg.payload_parameter), None)
        if payload is None:
            raise PlanError(f"{cfg.source} [plant]: payload_parameter '{cfg.payload_parameter}' is not a parameter of "
                            f"{cfg.model} (its parameters: {dyn.plant.parameter_names}); \"\" if nothing leaves the "
                            "arm at the release")
        if not same_unit(payload.unit, "kg"):    # it is set to 0 after the release: a length or g there is no plant
            raise PlanError(f"{cfg.source} [plant]: payload_parameter '{cfg.payload_parameter}' must be a mass (unit "
                            f"kg) of {cfg.model}, the mass that leaves the arm at the release; its unit is "
                            f"{payload.unit!r}")
    for k in cfg.overrides:
        if k not in dyn.plant.parameter_names:
            raise PlanError(f"{cfg.source} [plant]: override '{k}' is not a parameter of {cfg.model}")
