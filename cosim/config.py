"""Co-simulation configuration: the TOML file (cosim/configs/*.toml) read, checked and merged with a scenario.

Input: a TOML file with sections [run], [plant], [controller], [ball], [scenarios.<name>]
(and optionally [bus] for the CAN transports of cosim/can_bus.py, [sweep] for `--sweep`: cosim/sweep.py), see
cosim/configs/default.toml for every field and its meaning.
Output: a `CosimConfig`; any malformed or unknown field raises `ConfigError`
naming the file and the field.
"""
from __future__ import annotations

import math

from dataclasses import dataclass, field
from pathlib import Path

from tomlconfig import DefaultConfig, check_fields, read_toml


class ConfigError(ValueError):
    pass


DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "default.toml"   # documents every field


RUN_KEYS = {"loop", "scenario", "transport", "step", "interface", "integrator", "substeps", "cvode_rtol", "release", "extra_time", "progress",
            "release_payload"}
PLANT_KEYS = {"model", "inputs", "q", "dq", "motor_q", "motor_dq", "spring_torque", "end_effector", "start",
              "parameter_names", "fmu_parameters", "fmu_model_name"}
CONTROLLER_KEYS = {"link_coordinates", "drive_coordinates", "compliant", "stiffness", "damping_ratio", "feedforward", "kuka_axes",
                   "delay_ticks", "lookahead_ticks", "compliant_hold"}
BALL_KEYS = {"drag", "mass", "radius", "drag_coefficient", "air_density", "arm_radius"}
SCENARIO_KEYS = {"description", "seed", "friction", "friction_compensation", "mismatch", "encoder_resolution", "encoder_noise",
                 "velocity_noise", "extra_delay_ticks", "command_loss_rate", "status_loss_rate", "bus_faults",
                 "parameters"}
SWEEP_KEYS = {"base", "factors", "extra_delay_ticks"}
# a [sweep] factor scales a plant parameter: beyond these it is no model error but another robot (a typo's 100)
SWEEP_FACTOR_BOUNDS = (0.1, 10.0)


@dataclass
class Scenario:
    name: str
    description: str = ""
    seed: int = 0
    friction: dict[str, float] = field(default_factory=dict)  # plant parameters set to these values
    # the friction the controller knows of and compensates (plant parameter names and the controller's values;
    # robot_model.friction_compensation): the paper assumes friction "negligible or compensated by control"
    friction_compensation: dict[str, float] = field(default_factory=dict)
    mismatch: dict[str, float] = field(default_factory=dict)  # plant parameter = factor x planned value
    parameters: dict[str, float] = field(default_factory=dict)  # other plant parameters set by name
    encoder_resolution: float = 0.0
    encoder_noise: float = 0.0
    velocity_noise: float = 0.0
    extra_delay_ticks: int = 0
    command_loss_rate: float = 0.0
    status_loss_rate: float = 0.0
    bus_faults: dict = field(default_factory=dict)  # handed to the CAN transport
    table: str = ""     # where it comes from, for messages (default: [scenarios.<name>]; a sweep case's own)

    def __post_init__(self):
        self.table = self.table or f"[scenarios.{self.name}]"


@dataclass
class SweepSpec:
    """[sweep]: the cases of `python -m cosim --sweep` (cosim/sweep.py), one model error at a time on `base`."""
    base: str                                   # the scenario each case changes
    factors: dict[str, list[float]]             # plant parameter -> factors of its value in `base`, one case each
    extra_delay_ticks: list[int]                # ticks of delay added to base's, one case each


@dataclass
class CosimConfig:
    path: Path
    scenario: Scenario
    transport: str
    step: float
    integrator: str
    substeps: int
    cvode_rtol: float
    release: str
    loop: str
    extra_time: float | str     # s simulated after the release, or "braking" (CosimSession.time_after_release)
    progress: bool
    release_payload: bool       # the plan's payload (plan.json release.payload) leaves the plant at the release
    plant: dict
    controller: dict
    ball: dict
    bus: dict
    scenarios: list[str]
    interface: str = "auto"     # which interface of an FMU with both (fmu_plant.open_plant): auto | cs | me
    sweep: SweepSpec | None = None      # [sweep], if the config has one
    scenario_defs: dict = field(default_factory=dict)   # every [scenarios.<name>], read and checked


# Upper bounds of the sensor and ball fields: far beyond any encoder or ball, but an absurd value was run as if it
# were one (encoder_noise = 1e300 ran to "1254 torque-limit violations", air_density = 1e300 to scipy's overflow
# warnings and "the ball did not reach the floor") instead of being named as the typo it is.
SENSOR_BOUNDS = {"encoder_resolution": 0.1,     # rad per count: 63 counts per turn
                 "encoder_noise": 0.1,          # rad, standard deviation (the LWR4+'s is about 2e-5)
                 "velocity_noise": 10.0}        # rad/s, standard deviation (the LWR4+'s joints are capped at 1.7-3.1)
BALL_BOUNDS = {"radius": 1.0,                   # m
               "arm_radius": 1.0,               # m
               "drag_coefficient": 10.0,        # a sphere's is 0.1-0.5, a flat plate's about 2
               "air_density": 1000.0}           # kg/m^3: water


def _toml_list_of(names) -> str:
    return "[" + ", ".join(f'"{n}"' for n in names) + "]"


def _check_keys(where: str, table: dict, allowed: set[str], path: Path):
    check_fields(table, allowed, f"{path} [{where}]", ConfigError, DEFAULT_CONFIG.name)


def _names(path, where, table, key, n=None):
    v = table.get(key)
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise ConfigError(f"{path}: [{where}] {key} must be a list of variable names, got {v!r}")
    if n is not None and len(v) != n:
        raise ConfigError(f"{path}: [{where}] {key} must have {n} entries, has {len(v)}")
    return v


def _number(path, where, key, v, lo=None, hi=None, integer=False, above=None):
    """`v` if it is a finite number (an integer if `integer`) within [lo, hi] and greater than `above`. TOML
    has nan and inf literals, and a nan passes every comparison: an encoder_noise = nan was taken as no noise."""
    ok = isinstance(v, int) if integer else isinstance(v, (int, float)) and math.isfinite(v)
    if isinstance(v, bool) or not ok:
        raise ConfigError(f"{path}: [{where}] {key} must be {'an integer' if integer else 'a finite number'}, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi) or (above is not None and v <= above):
        bounds = [f">= {lo}" if lo is not None else None, f"> {above}" if above is not None else None,
                  f"<= {hi}" if hi is not None else None]
        raise ConfigError(f"{path}: [{where}] {key} = {v} must be {' and '.join(b for b in bounds if b)}")
    return v


def _extra_time(path, v):
    """[run] extra_time: seconds in [0, 10], or "braking" (through the plan's braking segment, or the stop of a plan
    without one: CosimSession.time_after_release)."""
    if isinstance(v, str):
        if v != "braking":
            raise ConfigError(f'{path}: [run] extra_time must be a number of seconds in [0, 10] or "braking" (through '
                              f"the plan's braking segment, or 0.5 s of the stop of a plan without one), got {v!r}")
        return v
    return float(_number(path, "run", "extra_time", v, 0.0, 10.0))


def _float_table(path, where, key, v):
    if not isinstance(v, dict) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v.values()):
        raise ConfigError(f"{path}: [{where}] {key} must be a table of name = number, got {v!r}")
    bad = [k for k, x in v.items() if not math.isfinite(x)]
    if bad:
        raise ConfigError(f"{path}: [{where}] {key}: {', '.join(f'{k} = {v[k]}' for k in bad)} must be finite")
    return {k: float(x) for k, x in v.items()}


_DEFAULTS = DefaultConfig(DEFAULT_CONFIG)


def controller_notes(cfg: "CosimConfig") -> list[str]:
    """Warnings of a [controller] that runs, but likely not as meant: a feed-forward lookahead that is not the
    command delay + half a tick (a config copied from the default and given another delay_ticks keeps 1.5, and
    the planned torques then act a tick off their time, silently)."""
    ctrl, notes = cfg.controller, []
    centred = ctrl["delay_ticks"] + 0.5
    if ctrl["lookahead_ticks"] != centred:
        notes.append(f"{cfg.path} [controller] lookahead_ticks = {ctrl['lookahead_ticks']:g} is not delay_ticks + 0.5 "
                     f"= {centred:g}: the planned torques are fed forward off the centre of the tick they act in "
                     f"(leave lookahead_ticks out to have it so)")
    return notes


def _default(section: str, key: str):
    """A [run], [controller] or [ball] field that a config leaves out takes the default config's value
    (DEFAULT_CONFIG documents each one), so that the numbers live in one place: before, config.py had its own
    (2 RK4 substeps instead of 3; a ball of 1 kg, and a KeyError in the metrics for a field left out)."""
    return _DEFAULTS.value(section, key)


def _scenario(path: Path, name: str, sc_raw) -> "Scenario":
    """One [scenarios.<name>] table, every field checked."""
    where = f"scenarios.{name}"
    if not isinstance(sc_raw, dict):
        raise ConfigError(f"{path}: [{where}] must be a table")
    _check_keys(where, sc_raw, SCENARIO_KEYS, path)
    sc = Scenario(name=name, description=str(sc_raw.get("description", "")))
    sc.seed = _number(path, where, "seed", sc_raw.get("seed", 0), 0, integer=True)
    for key in ("friction", "friction_compensation", "mismatch", "parameters"):
        setattr(sc, key, _float_table(path, where, key, sc_raw.get(key, {})))
    for key, hi in SENSOR_BOUNDS.items():
        setattr(sc, key, float(_number(path, where, key, sc_raw.get(key, 0.0), 0.0, hi)))
    sc.extra_delay_ticks = _number(path, where, "extra_delay_ticks", sc_raw.get("extra_delay_ticks", 0), 0, 100, integer=True)
    for key in ("command_loss_rate", "status_loss_rate"):
        setattr(sc, key, float(_number(path, where, key, sc_raw.get(key, 0.0), 0.0, 0.9)))
    sc.bus_faults = sc_raw.get("bus_faults", {})
    if not isinstance(sc.bus_faults, dict):
        raise ConfigError(f"{path}: [{where}] bus_faults must be a table")
    if sc.bus_faults:   # checked here, whatever the transport: under a CAN one it had been refused after the FMU
        from .can_bus import TransportConfigError, split_faults      # loaded, without the file or the field

        try:
            split_faults(sc.bus_faults, f"[{where}] bus_faults")
        except TransportConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    if "description" not in sc_raw:     # the one field default.toml documents as required
        raise ConfigError(f"{path}: [{where}] has no description: give one line saying what the scenario changes "
                          "against the plan (its report's title)")
    return sc


def _sweep(path: Path, table, scenarios: dict[str, "Scenario"], default_base: str, base_given: str | None) -> SweepSpec:
    """[sweep], every field checked: `base` a defined scenario (default: [run] scenario; `base_given` instead,
    --scenario's), `factors` a table of parameter name = list of factors within SWEEP_FACTOR_BOUNDS, neither 1 nor
    given twice, `extra_delay_ticks` a list of integers 1..100 (with the base's own at most 100); at least one case.
    Whether each name is a parameter of the plant is checked by the sweep (cosim/sweep.py), which has the plant."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [sweep] must be a table")
    _check_keys("sweep", table, SWEEP_KEYS, path)
    base = table.get("base", default_base) if base_given is None else base_given
    if not isinstance(base, str) or base not in scenarios:
        raise ConfigError(f"{path}: [sweep] base must name a [scenarios.<name>] table, got {base!r}; defined: "
                          f"{', '.join(scenarios)}")
    factors = table.get("factors", {})
    if not isinstance(factors, dict):
        raise ConfigError(f"{path}: [sweep] factors must be a table of parameter name = list of factors, e.g. "
                          f'{{ "m[1]" = [0.95, 1.05] }}, got {factors!r}')
    lo, hi = SWEEP_FACTOR_BOUNDS
    parsed = {}
    for name, values in factors.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: [sweep] factors \"{name}\" must be a non-empty list of factors, got {values!r}")
        parsed[name] = [float(_number(path, "sweep", f'factors "{name}"[{i}]', v, lo, hi))
                        for i, v in enumerate(values)]
        # a case the same as another, or as the base, is a typo: its row would pass for a finding
        same = sorted({f for f in parsed[name] if parsed[name].count(f) > 1 or f == 1.0})
        if same:
            raise ConfigError(f"{path}: [sweep] factors \"{name}\" = {values}: {', '.join(f'{f:g}' for f in same)} "
                              f"{'is' if len(same) == 1 else 'are'} "
                              f"{'the base itself' if same == [1.0] else 'given twice, or 1 (the base itself)'}")
    delays = table.get("extra_delay_ticks", [])
    if not isinstance(delays, list):
        raise ConfigError(f"{path}: [sweep] extra_delay_ticks must be a list of ticks, e.g. [1, 2], got {delays!r}")
    delays = [_number(path, "sweep", f"extra_delay_ticks[{i}]", v, 1, 100, integer=True) for i, v in enumerate(delays)]
    if len(set(delays)) < len(delays):
        raise ConfigError(f"{path}: [sweep] extra_delay_ticks = {delays} gives a delay twice")
    over = [d for d in delays if scenarios[base].extra_delay_ticks + d > 100]
    if over:    # the bound of a scenario's own extra_delay_ticks, for the delay the case runs
        raise ConfigError(f"{path}: [sweep] extra_delay_ticks {over[0]} with the {scenarios[base].extra_delay_ticks} "
                          f"of {scenarios[base].table} is more than 100 ticks")
    if not parsed and not delays:
        raise ConfigError(f"{path}: [sweep] has no case: give factors (a plant parameter scaled) or extra_delay_ticks")
    return SweepSpec(base=base, factors=parsed, extra_delay_ticks=delays)


def load_config(path: str | Path, scenario: str | None = None, transport: str | None = None,
                integrator: str | None = None, interface: str | None = None,
                sweep_base: str | None = None) -> CosimConfig:
    """The config at `path`, every field checked; `scenario` (--scenario) the one to run, `sweep_base` the [sweep]
    base instead of its own (--sweep --scenario)."""
    path = Path(path)
    raw = read_toml(path, ConfigError)
    check_fields(raw, {"run", "plant", "controller", "ball", "scenarios", "bus", "sweep"}, str(path), ConfigError,
                 kind="section")
    missing = [sec for sec in ("plant", "controller", "scenarios") if sec not in raw]
    if missing:     # all of them in one message: one at a time, a config of a few lines took a run per section
        one = len(missing) == 1
        raise ConfigError(f"{path}: section{'' if one else 's'} {', '.join(f'[{s}]' for s in missing)} "
                          f"{'is' if one else 'are'} missing: the sections [plant], [controller] and [scenarios] "
                          f"describe the robot, its FMU and the scenarios, so no default fills them; {DEFAULT_CONFIG} "
                          "has the LWR4+'s, to copy and edit")
    for sec in ("run", "ball"):     # every field of these has a default (DEFAULT_CONFIG)
        raw.setdefault(sec, {})
    run, plant, ctrl, ball = raw["run"], raw["plant"], raw["controller"], raw["ball"]
    _check_keys("run", run, RUN_KEYS, path)
    _check_keys("plant", plant, PLANT_KEYS, path)
    _check_keys("controller", ctrl, CONTROLLER_KEYS, path)
    _check_keys("ball", ball, BALL_KEYS, path)

    n = len(_names(path, "plant", plant, "inputs"))
    for key in ("q", "dq"):
        _names(path, "plant", plant, key, n)
    m = len(_names(path, "plant", plant, "motor_q"))
    for key in ("motor_dq", "spring_torque"):
        _names(path, "plant", plant, key, m)
    _names(path, "plant", plant, "end_effector", 4)
    if not isinstance(plant.get("model"), str):
        raise ConfigError(f"{path}: [plant] model must be the Modelica class name of the plant")
    if not isinstance(plant.get("fmu_model_name", plant["model"]), str) or not plant.get("fmu_model_name", "-"):
        raise ConfigError(f"{path}: [plant] fmu_model_name must be the modelName of the FMU's modelDescription.xml "
                          f"(a string; default: [plant] model), got {plant.get('fmu_model_name')!r}")
    for key in ("start", "parameter_names"):
        v = plant.get(key, {})
        if not isinstance(v, dict) or not all(isinstance(s, str) for s in v.values()):
            raise ConfigError(f"{path}: [plant] {key} must be a table of name = \"FMU variable\"")
    plant.setdefault("parameter_names", {})
    plant["fmu_parameters"] = _float_table(path, "plant", "fmu_parameters", plant.get("fmu_parameters", {}))

    _names(path, "controller", ctrl, "link_coordinates", n)
    _names(path, "controller", ctrl, "drive_coordinates", n)
    for key in ("stiffness", "damping_ratio", "compliant"):
        v = ctrl.get(key)
        if not isinstance(v, list) or len(v) != n:
            raise ConfigError(f"{path}: [controller] {key} must be a list of {n} entries (one per joint), got {v!r}")
    if not all(isinstance(b, bool) for b in ctrl["compliant"]):
        raise ConfigError(f"{path}: [controller] compliant must be a list of true/false")
    for i, (k, xi) in enumerate(zip(ctrl["stiffness"], ctrl["damping_ratio"])):
        # the index counts from 0 and the joints from 1: the link coordinate named with it
        of = f" (of {ctrl['link_coordinates'][i]})"
        _number(path, "controller", f"stiffness[{i}]{of}", k, 0.0, 5000.0)  # public descriptions: 0..5000 N.m/rad
        _number(path, "controller", f"damping_ratio[{i}]{of}", xi, 0.0, 1.0)
    for i, c in enumerate(ctrl["compliant"]):
        if c and ctrl["stiffness"][i] != 0:
            raise ConfigError(f"{path}: [controller] joint {i + 1} is compliant, so its stiffness must be 0 (paper "
                              f"IV.A); the compliant joints are the model's elastic ones, each driven by its motor "
                              f"(drive_coordinates): check that compliant marks those")
    if "kuka_axes" in ctrl:     # fri_reference.csv in the run folder: the only mapping known (cosim/kuka_joints.py)
        from .kuka_joints import AXES

        if ctrl["kuka_axes"] != list(AXES):
            raise ConfigError(f"{path}: [controller] kuka_axes must be {_toml_list_of(AXES)} (the LWR4+ axes of the "
                              f"joints, A1 = E1 = A4 = A6 = 0: the one mapping cosim/kuka_joints.py knows), got "
                              f"{ctrl['kuka_axes']!r}; leave it out for another arm")
    for key in ("feedforward", "delay_ticks", "compliant_hold"):
        ctrl.setdefault(key, _default("controller", key))
    # left out, the feed-forward is centred on the interval each command acts in: its delay + half a tick
    ctrl.setdefault("lookahead_ticks", ctrl["delay_ticks"] + 0.5 if isinstance(ctrl["delay_ticks"], int) else None)
    for key in ("feedforward", "compliant_hold"):
        if not isinstance(ctrl[key], bool):
            raise ConfigError(f"{path}: [controller] {key} must be true or false, got {ctrl[key]!r}")
    _number(path, "controller", "delay_ticks", ctrl["delay_ticks"], 1, 100, integer=True)
    _number(path, "controller", "lookahead_ticks", ctrl["lookahead_ticks"], 0.0, 100.0)

    for key in BALL_KEYS:
        ball.setdefault(key, _default("ball", key))
    if ball["mass"] != "plan":     # "plan": the plan's payload, its mass in the run's plant (CosimSession.ball_mass)
        if isinstance(ball["mass"], str):
            raise ConfigError(f"{path}: [ball] mass must be \"plan\" (the mass of the payload the plan releases) "
                              f"or a number of kg > 0, got {ball['mass']!r}")
        _number(path, "ball", "mass", ball["mass"], above=0.0)      # the drag's deceleration divides by it
    for key, hi in BALL_BOUNDS.items():
        _number(path, "ball", key, ball[key], 0.0, hi)
    for key in RUN_KEYS:
        run.setdefault(key, _default("run", key))

    scenarios = raw["scenarios"]
    if not isinstance(scenarios, dict) or not scenarios:
        raise ConfigError(f"{path}: [scenarios] must define at least one [scenarios.<name>] table")
    name = run["scenario"] if scenario is None else scenario     # --scenario "" is a name, not the default
    if not isinstance(name, str):   # a list or table was a TypeError (unhashable) here
        raise ConfigError(f"{path}: [run] scenario must be the name of a [scenarios.<name>] table, got {name!r}; "
                          f"defined: {', '.join(scenarios)}")
    if name not in scenarios:
        import difflib

        close = difflib.get_close_matches(name, list(scenarios), 1, 0.6) if isinstance(name, str) else []
        raise ConfigError(f"{path}: scenario '{name}' is not defined"
                          f"{f' (did you mean {close[0]}?)' if close else ''}; defined: {', '.join(scenarios)}")
    # every scenario is checked, not only the one run: a bad field in another surfaced only when that one was run
    parsed = {n: _scenario(path, n, table) for n, table in scenarios.items()}
    sc = parsed[name]

    integ = run["integrator"] if integrator is None else integrator
    if integ not in ("fmu", "rk4", "rk4-python", "cvode"):
        where = f"--integrator '{integ}'" if integrator is not None else f"{path}: [run] integrator '{integ}'"
        raise ConfigError(f"{where} unknown; choose fmu, rk4, rk4-python or cvode")
    iface = run["interface"] if interface is None else interface
    if iface not in ("auto", "cs", "me"):
        where = f"--interface '{iface}'" if interface is not None else f"{path}: [run] interface {iface!r}"
        raise ConfigError(f"{where} unknown; choose auto (an FMI 2.0 FMU's Co-Simulation where it has one, else its "
                          "Model Exchange), cs (Co-Simulation) or me (Model Exchange)")
    if iface == "me" and integ == "fmu":
        where = "--integrator fmu" if integrator is not None else f"{path}: [run] integrator = \"fmu\""
        raise ConfigError(f"{where} is a Co-Simulation FMU's own integration, but the interface asked for is Model "
                          "Exchange (interface 'me'): choose rk4, rk4-python or cvode")
    release = run["release"]
    if release not in ("time", "theta"):
        raise ConfigError(f"{path}: [run] release must be \"time\" or \"theta\", got {release!r}")
    if not isinstance(run["release_payload"], bool):
        raise ConfigError(f"{path}: [run] release_payload must be true or false, got {run['release_payload']!r}")
    loop = run["loop"]
    if loop not in ("auto", "python"):
        raise ConfigError(f"{path}: [run] loop must be \"auto\" (compiled controller tick when the transport is direct) "
                          f"or \"python\" (always the Python blocks), got {loop!r}")
    transport_used = run["transport"] if transport is None else transport
    if not isinstance(transport_used, str) or not transport_used.strip():
        # "" went to direct calls in silence, reported as "none"
        where = "--transport" if transport is not None else f"{path}: [run] transport"
        raise ConfigError(f"{where} must name a transport: none, virtual or <python-can interface>:<channel>, "
                          f"got {transport_used!r}")
    bus = raw.get("bus", {})
    if not isinstance(bus, dict):
        raise ConfigError(f"{path}: [bus] must be a table")
    if transport is not None and transport.strip().lower() in ("none", "direct"):
        bus = {}    # --transport none: direct calls, as its help says, over a [bus] table (it ran on the bus)
    sweep = _sweep(path, raw["sweep"], parsed, run["scenario"], sweep_base) if "sweep" in raw else None
    return CosimConfig(
        path=path, scenario=sc, sweep=sweep, scenario_defs=parsed,
        transport=transport_used,
        step=float(_number(path, "run", "step", run["step"], 1e-5, 0.1)),
        integrator=integ, interface=iface,
        substeps=_number(path, "run", "substeps", run["substeps"], 1, 1000, integer=True),
        cvode_rtol=float(_number(path, "run", "cvode_rtol", run["cvode_rtol"], 1e-14, 1e-2)),
        release=release, loop=loop,
        extra_time=_extra_time(path, run["extra_time"]),
        progress=bool(run["progress"]), release_payload=run["release_payload"],
        plant=plant, controller=ctrl, ball=ball, bus=bus, scenarios=list(scenarios),
    )
