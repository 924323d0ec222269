"""One co-simulation run of the planned pitch, and its results written atomically.

`CosimSession(config, plan_dir, fmu_path)` loads the plant model, the plan and the FMU
once (the FMU is instantiated once and reset per run); `session.run()` co-simulates the
configured scenario and returns a `RunResult`; `write_run(result, out_dir)` writes
cosim.csv, metrics.json, fig4_joints.png, fig3_flight.png and report.md into a
temporary directory and renames it onto `out_dir` (an earlier run there survives any
failure). `write_failed(...)` keeps a failed run's partial log in `<out_dir>.failed/`.
"""
from __future__ import annotations

import json
import math
import shutil
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from atomicdir import atomic_directory
from model.provenance import (parameter_differences, plant_record, probe_value_differences, record_differences,
                              source_folder)

from .config import CosimConfig
from .fmu_plant import FmuError, PlantSide, ProbeNotApplicable, SimulationDiverged, fmu_kind, open_plant
from .impedance_controller import JointImpedanceLaw
from .loop import LoopLog, run_loop
from .packet_loss import LossyTransport
from .pitch_client import PitchClient
from .plan import ChainKinematics, Plan, load_plan, plant_record_of, source_make_variables
from .robot_model import RobotModel, RobotModelError, build_robot_functions, friction_compensation
from .sensors import JointSensors


# [run] extra_time = "braking": the hold simulated after the plan's braking segment, long enough to see the arm
# stay at rest (the default braking ends 0.36 s after the release)
HOLD_AFTER_BRAKING_S = 0.1
# [run] extra_time = "braking" on a plan without one: the client's hold of the release pose (PitchClient.reference),
# simulated for this long. It is the stop this client would make a real arm do, not a planned one, so its limit
# violations are counted and reported (before, such a run ended at the release and its report was clean)
STOP_WITHOUT_BRAKING_S = 0.5
# the [plant] fields that name the FMU variables the run reads (its outputs), in the order of the plant side's buffer
OUTPUT_FIELDS = ("q", "dq", "motor_q", "motor_dq", "spring_torque", "end_effector")


def _export_again(plant, fmu_path: Path, foreign: bool = False) -> str:
    """How to export the FMU again from the source `plant` was read from, into the FMU's folder, with the files that
    writes (their names follow the model, whatever the stale FMU is called); make fmu rebuilds fmus/ for the
    Makefile's MODEL and MODELICA_DIR. An FMU of another tool (`foreign`: no record) is exported again with that
    tool: the project's export would put its own FMUs in its place."""
    import shlex

    from export.build import fmu_names

    folder, variables = source_make_variables(plant)
    if foreign:
        return (f"export it again from this source ({shlex.quote(str(folder))}) with the tool that made it, or give "
                f"--modelica-dir the source it was exported from (python -m export --model {plant.name} --modelica-dir "
                f"{shlex.quote(str(folder))} --out DIR writes the project's own FMUs of this source, whose [plant] "
                "mapping is the model's own names)")
    out = Path(fmu_path).parent
    written = " and ".join(str(out / name) for name in fmu_names(plant.name).values())
    return (f"export it again from this source: python -m export --model {plant.name} --modelica-dir "
            f"{shlex.quote(str(folder))} --out {shlex.quote(str(out))}, which writes {written} (give one as --fmu; "
            f"{' '.join(['make fmu', *variables])} does the same into fmus/), or give --modelica-dir the source it "
            "was exported from")


class CosimError(RuntimeError):
    pass


def _same_at_probe_points(model: np.ndarray, other: np.ndarray) -> bool:
    """One quantity's values at the probe points agree, to model/provenance.py's tolerance."""
    return probe_value_differences(model[:, None], other[:, None], ["-"], "outputs", "-") is None


def _toml_list(values) -> str:
    """[1, true, "q[1]"] as written in a TOML config (for a message that shows the line to write)."""
    return "[" + ", ".join(("true" if v else "false") if isinstance(v, bool) else f'"{v}"' for v in values) + "]"


@dataclass
class RunResult:
    config: CosimConfig
    plan: Plan
    log: LoopLog
    t: np.ndarray  # tick times, N + 1
    ref: dict  # reference arrays at the ticks
    release: dict  # cosim release state and the ball flights
    metrics: dict
    output_names: list[str]
    layout: dict  # role -> slice into log.y columns
    plant_parameters: dict = field(default_factory=dict)
    # what the FRI client commanded as its reference at each tick (PitchClient: q_ref, dq_ref, tau_ref, holding)
    commanded: dict = field(default_factory=dict)


def transport_spec(cfg: CosimConfig):
    """The exchange a run of `cfg` uses: "none" (direct calls), or what cosim/can_bus.py's make_transport takes: the
    [bus] table with --transport's kind over its own (cfg.transport), or the --transport string."""
    if not cfg.bus:
        return cfg.transport
    spec = dict(cfg.bus)
    if cfg.transport != "none":
        spec.pop("interface", None)
        spec["kind"] = cfg.transport
    return spec


class CosimSession:
    """Plant model + plan + FMU, loaded once; `run()` as often as needed (module docstring)."""

    run_kinematics = None   # the run's plant's joints, set by run() (cosim/metrics.py run_kinematics)
    closed = False      # set by close(), after which run() is refused (the plant side may be another kind than
                        # an FMU's: benchmarks/bench_cosim.py runs its CasADi reference plant)

    def __init__(self, config: CosimConfig, plan_dir: str | Path, fmu_path: str | Path, plant=None,
                 modelica_dir: str | Path | None = None):
        from model import MODELICA_DIR, ModelicaError, load_plant

        self.config = config
        pc = config.plant
        # the controller's robot model from the same Modelica package as the FMU (export's --modelica-dir)
        modelica_dir = Path(modelica_dir) if modelica_dir is not None else MODELICA_DIR
        if plant is None and not modelica_dir.is_dir():
            raise CosimError(f"--modelica-dir {modelica_dir}: not a directory (the directory holding the Modelica "
                             "package)")
        try:
            self.plant = plant or load_plant(pc["model"], modelica_dir)
        except ModelicaError as exc:
            raise CosimError(f"{config.path}: [plant] model '{pc['model']}' cannot be loaded: {exc}") from exc
        self.plan = load_plan(plan_dir, self.plant, controller_step=config.step,
                              parameters_set=self._parameters_set_absolutely(), cosim_config=config.path)
        # the plant's declared defaults, by name: the values of the parameters that a plan.json leaves out
        self.parameter_defaults = dict(zip(self.plant.parameter_names, self.plant.parameter_vector()))
        self.ball_mass = self._ball_mass()
        n = self.plan.n_joints
        self.n = n
        self.m = self.plan.motor_q.shape[1]
        links = config.controller["link_coordinates"]
        drives = config.controller["drive_coordinates"]
        self.links, self.drives = links, drives
        self.motors = [c for c in self.plant.positions if c not in links]
        if len(pc["motor_q"]) != self.m:
            raise CosimError(f"{config.path}: [plant] motor_q names {len(pc['motor_q'])} motor angles, "
                             f"the plan has {self.m} elastic joints")
        self.elastic_joints = [links.index(self._link_of_motor(mc)) for mc in self.motors]
        self._check_controller_joints()
        # the tool point and joints of the plant's outputs (the path variable theta, the figures' arm)
        self.kinematics = ChainKinematics(self.plant, self.plan.parameters)
        if config.controller.get("kuka_axes"):
            # fri_reference.csv maps the plan onto the LWR4+ axes: only for a plant whose joints are where its DH
            # chain puts them (a two-link arm had crashed after the run; another three-link arm got a wrong mapping)
            from .kuka_joints import mapping_problem

            q = self.plan.q[[0, len(self.plan.q) // 2, -1]]
            wrong = mapping_problem(self.kinematics.all_points(q), q)
            if wrong:
                raise CosimError(f"{config.path}: [controller] kuka_axes maps the joints onto the LWR4+ axes, but "
                                 f"{self.plant.name} is not that arm: {wrong}; leave kuka_axes out for another arm")
        if self.kinematics.links != list(links):
            raise CosimError(f"{config.path}: [controller] link_coordinates {_toml_list(links)} are not the link "
                             f"angles of {self.plant.name}'s ball holder x, z, {_toml_list(self.kinematics.links)}: "
                             "the plan's q1..qn are those")
        names = pc["q"] + pc["dq"] + pc["motor_q"] + pc["motor_dq"] + pc["spring_torque"] + pc["end_effector"]
        o = 0
        self.layout = {}
        for role, size in (("q", n), ("dq", n), ("motor_q", self.m), ("motor_dq", self.m), ("spring", self.m), ("ee", 4)):
            self.layout[role] = slice(o, o + size)
            o += size
        self.output_names = names
        self.fmu_path = Path(fmu_path)
        # [run] integrator is for a Model Exchange FMU; a Co-Simulation FMU integrates itself (as the config says:
        # a script's session with the default config and the CS FMU was refused; the CLI refuses a --integrator
        # given for one). [run] interface picks one of an FMU that has both. An integrator "fmu" for a Model Exchange
        # FMU is refused by open_plant (it had run the master's RK4 in silence)
        integ = None if fmu_kind(self.fmu_path, config.interface) == "cs" else config.integrator
        # kept for the probe's own instance (_probe_fmu_equations)
        self._plant_side_args = dict(
            path=self.fmu_path, input_names=pc["inputs"], output_names=names, h=config.step, integrator=integ,
            interface=config.interface, substeps=config.substeps, rtol=config.cvode_rtol,
            expected_model=pc.get("fmu_model_name", self.plant.name), expected_states=len(self.plant.state_names),
            mapped=self._mapped_variables(),
            # the parameters that keep their model name in the FMU: taken, so no suggestion for another's
            reserved={n for n in self.plant.parameter_names if n not in pc.get("parameter_names", {})})
        self.plant_side: PlantSide = open_plant(**self._plant_side_args)
        try:
            self._check_fmu_declarations()
        except BaseException:
            self.plant_side.close()
            raise
        # the controller's own model of the robot: the planner's parameters (e.g. its Ks). The robot's impedance law
        # adds its gravity torques G(q_msr) and the client subtracts the same, so the ball's share cancels; the
        # hold after the release feeds forward G(q_hold) of the arm without the ball where it left the plant
        self.robot_model = RobotModel(self.plant, self.plan.parameters, links, drives)
        pay = self.plan.payload
        self.hold_model = (RobotModel(self.plant, {**self.plan.parameters, pay["parameter"]: 0.0}, links, drives)
                           if pay is not None and config.release_payload else self.robot_model)
        release = self.payload_release()
        if release is not None:
            try:    # before any run: an FMU whose payload parameter cannot be set mid-run is refused here
                release.check(self.plant_side)
            except (FmuError, ValueError) as exc:
                self.plant_side.close()
                raise CosimError(f"{config.path}: the ball's mass {pay['parameter']} (plan.json release.payload), FMU "
                                 f"variable '{release.fmu_name}' ([plant] parameter_names), cannot be set to 0 at the "
                                 f"release: {exc}; [run] release_payload = false keeps the ball in the plant") from exc
            except BaseException:
                self.plant_side.close()
                raise

    def _mapped_variables(self) -> dict[str, tuple[str, list[str]]]:
        """The FMU variables that a run reaches, by the [plant] field that names them, for the plant side to check
        all at once (PlantSide.require_mapped). First, a [plant] start or parameter_names whose keys are not the
        model's states or parameters (the mapping is model name = FMU name, and easily written backwards), or a
        start that leaves a state out, is refused naming them."""
        import difflib

        pc, plant, sc = self.config.plant, self.plant, self.config.scenario
        names, start = pc.get("parameter_names", {}), pc.get("start", {})
        for key, table, known, what in (("start", start, plant.state_names, "states"),
                                        ("parameter_names", names, plant.parameter_names, "parameters")):
            unknown = [k for k in table if k not in known]
            if unknown:
                hint = "; ".join(f"{k}: did you mean {', '.join(c)}?" for k in unknown
                                 if (c := difflib.get_close_matches(k, known, 2, 0.6)))
                raise CosimError(f"{self.config.path}: [plant] {key} maps {', '.join(unknown)}, which are not {what} of "
                                 f"{plant.name}: its keys are the model's names and its values the FMU's ("
                                 f"{key} = {{ \"model name\" = \"FMU name\" }}){'; ' + hint if hint else ''}")
        start = self._start_map()
        set_here = set(self.plan.parameters) | set(sc.friction) | set(sc.parameters) | set(sc.mismatch)
        mapped = {"[plant] inputs": ("input", list(pc["inputs"]))}
        mapped.update({f"[plant] {k}": ("output", list(pc[k])) for k in OUTPUT_FIELDS})
        # its values are what the FMU must have (its keys are the model's): said, as a newcomer read them as keys
        mapped["[plant] start (its values: the FMU's variables of the model's states)"] = (
            "state", [start[s] for s in plant.state_names])
        # every name the mapping gives (a typo there had turned off the probe and a start-value check), and the
        # parameters this run sets (a scenario's that the model lacks are named by plant_parameters())
        mapped["[plant] parameter_names"] = ("parameter", list(names.values()))
        mapped["[plant] parameter_names (the parameters this run sets)"] = ("parameter", [
            names.get(n, n) for n in sorted(set_here) if n in plant.parameter_names and n not in names])
        if self.plan.payload and self.config.release_payload:
            pay = self.plan.payload["parameter"]
            mapped["[plant] parameter_names (the ball's mass, set to 0 at the release; [run] release_payload = false "
                   "keeps the ball in the plant)"] = ("parameter", [names.get(pay, pay)])
        mapped["[plant] fmu_parameters"] = ("parameter", list(pc.get("fmu_parameters", {})))
        return mapped

    def _parameters_set_absolutely(self) -> set[str]:
        """The plant parameters that a run sets to values of its own, whatever the Modelica source declares: the
        scenario's friction and parameters, and those [plant] fmu_parameters fixes (by FMU name). Not the
        scenario's mismatch: it scales the plan's value or the declared one (plant_parameters), so a declaration
        that moved since the plan moves the plant it runs too."""
        sc = self.config.scenario
        fixed = self.config.plant.get("fmu_parameters", {})
        names = self.config.plant.get("parameter_names", {})
        return set(sc.friction) | set(sc.parameters) | {n for n in self.plant.parameter_names if names.get(n, n) in fixed}

    def _check_fmu_declarations(self) -> None:
        """The FMU must be exported from the Modelica source that the controller's model and the plan's check
        (cosim/plan.py) read: else it runs another robot. The project's FMUs carry the record of their plant
        (export/plant_record.py), compared parameter by parameter and at the probe points of its equations. Of
        any FMU, the parameters' declared start values must be the source's declarations; one without the record
        has its own equations probed where it can be (`_probe_fmu_equations`). Both skip the
        parameters that the session sets itself (the plan's, the scenario's; [plant] fmu_parameters), which do
        not run at the FMU's defaults."""
        names = self.config.plant.get("parameter_names", {})
        # the names plant_parameters() sets (its values are checked there, at the run), and the FMU-fixed ones
        set_here = set(self.plan.parameters) | self._parameters_set_absolutely() | set(self.config.scenario.mismatch)
        record = self.plant_side.plant_record()
        not_compared = ""           # what the record's mapping check left out, for plant_source
        if record is not None:      # the project's FMUs: parameters and equations, by name (FMU names are ours)
            try:
                problems = record_differences(self.plant, record, set_here, of="the FMU")
            except ValueError as exc:
                raise CosimError(f"FMU {self.fmu_path}: its plant record (modelDescription.xml <PlantRecord>) "
                                 f"{exc} (written by another version of the export, or edited? Export it again: "
                                 f"make fmu)") from None
            if not problems:
                not_compared = self._check_mapping_against_record(record)
            if problems:
                raise CosimError(
                    f"FMU {self.fmu_path} was exported from another plant than model {self.plant.name} as "
                    f"{source_folder(self.plant)} declares it now: {'; '.join(problems)}; {_export_again(self.plant, self.fmu_path)}")
        starts = {n: self.plant_side.parameter_start(names.get(n, n)) for n in self.plant.parameter_names
                  if n not in set_here}
        starts = {n: v for n, v in starts.items() if v is not None}
        stale = parameter_differences(self.plant, starts, of="the FMU")
        if stale:
            raise CosimError(
                f"FMU {self.fmu_path}: its parameters' start values are not the declarations of model {self.plant.name} "
                f"in {source_folder(self.plant)}: {'; '.join(stale[:5])}{f'; and {len(stale) - 5} more' if len(stale) > 5 else ''}. The "
                f"FMU was exported from another version of the model: "
                f"{_export_again(self.plant, self.fmu_path, foreign=record is None)}")
        # the project's FMUs too (10-20 ms): the record is the XML's, and an edit of the XML (two value references
        # swapped) left it matching while the binary computed another variable under a name (-37 % had run, "record
        # matches"); a probe that passes says nothing more for them
        probed = self._probe_fmu_equations()
        # what was checked, for metrics.json `plant_source` and the report
        self.plant_source = {
            "modelica": source_folder(self.plant),
            "plan": "record matches" if plant_record_of(self.plan) is not None else "no record, not checked",
            "plan_files": (f"{' and '.join(self.plan.files_checked)}, as the planner wrote them" if self.plan.files_checked
                           else "no digests, not checked"),
            "fmu": "record matches" + not_compared if record is not None else
            (f"no record, the start values of {len(starts)} parameters match" + (
                f" (not of those the run sets: {', '.join(sorted(skipped))})"
                if (skipped := set_here & set(self.plant.parameter_names)) else "") if starts else
             "no record, no parameter start value to compare") + f", {probed}"}

    def _mapped_state_outputs(self) -> list[tuple[str, str, str]]:
        """([plant] field and position, FMU variable, model state): the variables the run reads as the joint and
        motor angles and velocities ([plant] q and dq in the order of [controller] link_coordinates, which is the
        model's, motor_q and motor_dq in the model's order of its motors) are those states of the model."""
        pc, plant = self.config.plant, self.plant
        vel = lambda c: plant.velocities[plant.positions.index(c)]  # noqa: E731
        roles = (("q", self.links), ("dq", [vel(c) for c in self.links]), ("motor_q", self.motors),
                 ("motor_dq", [vel(c) for c in self.motors]))
        return [(f"{key}[{k + 1}]", f, c) for key, states in roles for k, (f, c) in enumerate(zip(pc[key], states))]

    def _mapped_references(self, probe: dict) -> list[tuple[str, str, str, np.ndarray]]:
        """What the run reads each mapped FMU variable as, with the model's values of that at the points of `probe`
        (a plant record's probe, model/provenance.py): ([plant] field and position, FMU variable, what it is read
        as, values). The joint and motor angles and velocities (`_mapped_state_outputs`); [plant] end_effector the
        ball holder's x, z, xd, zd, the outputs the planner reads (eq. (15)); spring_torque, which the controller
        reads as an elastic joint's measured torque, K (delta - q) of that joint (K as its motor feels it,
        cosim/robot_model.py), where an output of the model is that at every probe point (else it is not compared,
        `_springs_not_compared`: a spring with a damper of one's own)."""
        pc, plant = self.config.plant, self.plant
        if not probe["x"]:      # a record without probe points (a model's domain missed them all): nothing to compare
            return []
        x, y, states, outs = np.array(probe["x"]), np.array(probe["y"]), probe["states"], probe["outputs"]
        refs = [(where, f, f"the state {c}", x[:, states.index(c)]) for where, f, c in self._mapped_state_outputs()]
        refs += [(f"end_effector[{k + 1}]", f, f"the ball holder's {o}", y[:, outs.index(o)])
                 for k, (f, o) in enumerate(zip(pc["end_effector"], ("x", "z", "xd", "zd"))) if o in outs]
        stiffness = build_robot_functions(plant, probe["parameters"], self.links, self.drives)
        for k, (f, m) in enumerate(zip(pc["spring_torque"], self.motors)):
            j, link = self.drives.index(m), self._link_of_motor(m)
            spring = np.array([float(stiffness([r[states.index(c)] for c in self.links])[2][j])
                               * (r[states.index(m)] - r[states.index(link)]) for r in x])
            same = [o for i, o in enumerate(outs) if _same_at_probe_points(spring, y[:, i])]
            if same:
                refs.append((f"spring_torque[{k + 1}]", f, f"the spring torque of {m} (the model's "
                             f"{' or '.join(same[:2])})", spring))
        return refs

    def _springs_not_compared(self, refs: list) -> str:
        """For `plant_source`: the [plant] spring_torque entries that `_mapped_references` (`refs`) could not
        compare ("" if none, or if there were no probe points to compare at)."""
        if not refs:
            return ""
        compared = {where for where, *_ in refs}
        left = [f for k, f in enumerate(self.config.plant["spring_torque"]) if f"spring_torque[{k + 1}]" not in compared]
        return f"; not the spring torques {', '.join(left)}: no output of the model is K (delta - q) there" if left else ""

    def _mapping_problems(self, probe: dict, refs: list, values: dict[str, np.ndarray]) -> list[str]:
        """Each mapped FMU variable (`refs`: `_mapped_references` at `probe`) whose values at the probe points
        (`values`, by FMU variable; one left out is not compared) are not the model's values of what the run reads
        it as, in one sentence each, with the model state or output whose values they are, where one is."""
        x, y = np.array(probe["x"]), np.array(probe["y"])
        candidates = {**{n: x[:, i] for i, n in enumerate(probe["states"])},
                      **{n: y[:, i] for i, n in enumerate(probe["outputs"])}}
        said = []
        for where, f, what, model in refs:
            if f not in values or _same_at_probe_points(model, values[f]):
                continue
            of = [n for n, v in candidates.items() if _same_at_probe_points(v, values[f])]
            said.append(f"[plant] {where} = \"{f}\" is read as {what}, but " + (
                f"its values at the probe points are the model's {' or '.join(of[:2])}" if of else
                probe_value_differences(model[:, None], values[f][:, None], [what], "mapped outputs", "the FMU")))
        return said

    def _mapping_error(self, problems: list[str]) -> CosimError:
        return CosimError(f"{self.config.path}: the [plant] mapping reads FMU variables as other quantities than they "
                          f"are ([plant] q and dq in the order of [controller] link_coordinates, motor_q, motor_dq and "
                          f"spring_torque in the model's order of its motors, end_effector as x, z, xd, zd): "
                          f"{'; '.join(problems)}")

    def _check_mapping_against_record(self, record: dict) -> str:
        """The project's FMU (its variables are the model's): each variable the mapping reads as a joint or motor
        angle or velocity, the ball holder's position or velocity or a spring torque (`_mapped_references`) must be
        that, at the record's probe points (an output by its values there, a state by its name: the FMU's states
        carry the model's names); else the [plant] mapping names another's (a swapped q) and the controller would
        get the wrong joint, or the flight the wrong release. What it could not compare, for `plant_source`
        (`_springs_not_compared`)."""
        probe, ps, pc = record["probe"], self.plant_side, self.config.plant
        states = ps.state_names()
        # every entry of the fields the run reads as outputs: one that is neither (a derivative, an input, a
        # parameter: the record has no values of it to compare) had run, flying 0.18 m instead of 1.98 m
        wrong = [f"[plant] {key}[{k + 1}] = \"{f}\" (neither an output nor a state of the FMU)"
                 for key in OUTPUT_FIELDS
                 for k, f in enumerate(pc[key]) if f not in states and ps.variables[f].causality != "output"]
        if wrong:
            raise self._mapping_error(wrong)
        refs = self._mapped_references(probe)
        if not refs:
            return ""
        x, y = np.array(probe["x"]), np.array(probe["y"])
        values = {**{n: x[:, i] for i, n in enumerate(probe["states"]) if n in states},
                  **{n: y[:, i] for i, n in enumerate(probe["outputs"])}}
        problems = self._mapping_problems(probe, refs, values)
        if problems:
            raise self._mapping_error(problems)
        return self._springs_not_compared(refs)

    def _probe_fmu_equations(self) -> str:
        """Any FMU, another tool's and the project's own (whose record is its XML's, so that an XML edited after the
        export is caught here): its own equations evaluated at the source's probe
        points (model/provenance.py: every parameter moved off its value, states and inputs off rest) and
        compared with the source's there: the state derivatives through the [plant] name mapping (start,
        parameter_names, the order of inputs; [plant] fmu_parameters set as in the run), the outputs that the FMU
        has under the model's own names, and every variable the mapping names as a quantity of the model (joint and
        motor angles and velocities, the ball holder, the spring torques: `_mapped_references`). Both kinds of FMU:
        a Model Exchange FMU at states set in Continuous-Time Mode, a Co-Simulation FMU right after an
        initialisation from each probe point (ModelExchangePlant.evaluate_at, CoSimulationPlant.evaluate_at). On an
        instance of its own where the FMU allows a second one, so that the run's instance is never probed (an FMU
        whose fmi2Reset fails would not run after it); else on the run's, which is then freed and instantiated
        again for the run. CosimError where they differ (a mapping error where only the last differ); else what was
        done, for `plant_source` (where the FMU cannot be probed, why)."""
        ps = self.plant_side
        if not ps.state_names():
            return ("equations not probed (its modelDescription.xml declares no state derivatives, <ModelStructure> "
                    "<Derivatives>)")
        if ps.instantiated_once_only:
            # no second instance: the probe on the run's, which is then freed and made again for the run (a reset
            # would do, but an FMU whose fmi2Reset fails would not run after its probe)
            try:
                return self._probe_with(ps)
            finally:
                ps.close()
                self.plant_side = open_plant(**self._plant_side_args)
        own = open_plant(**self._plant_side_args)
        try:
            return self._probe_with(own)
        finally:
            own.close()

    def _probe_with(self, ps: PlantSide) -> str:
        """The probe of `_probe_fmu_equations` on the plant side `ps` (the FMU's, with state derivatives)."""
        from fmpy.fmi1 import FMICallException

        pc, plant = self.config.plant, self.plant
        probe = plant_record(plant, plant.parameter_vector())["probe"]
        if not probe["x"]:
            return "equations not probed (no probe point inside the model's domain)"
        names = pc.get("parameter_names", {})
        start_map = self._start_map()
        to_plant = {fmu: s for s, fmu in start_map.items() if s in plant.state_names}
        unmapped = [n for n in ps.state_names() if n not in to_plant]
        if unmapped:
            return (f"equations not probed (its states {', '.join(unmapped)} are not among the FMU variables that "
                    f"[plant] start maps the model's states to)")
        missing = [f"{s} ({start_map[s]})" for s in plant.state_names if start_map[s] not in ps.state_names()]
        if missing:     # another tool may have chosen other states: no derivative to compare for these
            return (f"equations not probed (the model's states {', '.join(missing)} are no states of the FMU: its "
                    f"<ModelStructure> <Derivatives> has {len(ps.state_names())}, the model {len(plant.state_names)})")
        params = {names.get(n, n): v for n, v in probe["parameters"].items()}
        absent = [f for f in params if f not in ps.variables or ps.variables[f].causality != "parameter"]
        if absent:
            return (f"equations not probed (it has no settable parameter {', '.join(absent[:5])} to set the probe's "
                    f"values)")
        # the FMU-only settings of the run too (a switch or a scale of another tool's FMU); the probe's values win
        params = {**pc.get("fmu_parameters", {}), **params}
        outputs = [n for n in plant.output_names if n in ps.variables and ps.variables[n].causality == "output"]
        refs = self._mapped_references(probe)
        by_role = list(dict.fromkeys(f for _, f, _, _ in refs))
        rows = [{start_map[s]: v for s, v in zip(probe["states"], x)} for x in probe["x"]]
        try:    # the inputs in the plant's order, as the run feeds them (tau1..n -> [plant] inputs)
            got, y = ps.evaluate_at(params, rows, np.asarray(probe["u"]), outputs + by_role)
        except ProbeNotApplicable as exc:
            return f"equations not probed ({exc})"
        except (FmuError, FMICallException) as exc:
            if getattr(exc, "status", 0) >= 4:      # fmi2Fatal / fmi3Fatal: the instance is gone, no run on it
                raise CosimError(f"FMU {self.fmu_path} failed fatally when its equations were probed: {exc}") from exc
            return f"equations not probed (the probe's values could not be set or evaluated: {exc})"
        label = lambda n, fmu: n if fmu == n else f"{n} (FMU {fmu})"  # noqa: E731
        differ = [d for d in (
            probe_value_differences(np.array(probe["xdot"]), np.array([[r[start_map[s]] for s in plant.state_names]
                                                                       for r in got]),
                                    [label(s, start_map[s]) for s in plant.state_names], "state derivatives", "the FMU"),
            probe_value_differences(np.array(probe["y"])[:, [plant.output_names.index(n) for n in outputs]],
                                    y[:, :len(outputs)], outputs, "outputs", "the FMU") if outputs else None) if d]
        values = {f: y[:, len(outputs) + i] for i, f in enumerate(by_role)}
        if not differ:
            mapped = self._mapping_problems(probe, refs, values)
            if mapped:      # its equations are the model's: the mapping names another quantity's variable
                raise self._mapping_error(mapped)
        else:               # besides the outputs named above (a stiffer spring's tau_s3 is not a mapping error too)
            differ += self._mapping_problems(probe, refs, {f: v for f, v in values.items() if f not in outputs})
        if differ and ps.plant_record() is not None:
            # the project's FMU, whose record matched: its modelDescription.xml does not describe its binary
            raise CosimError(
                f"FMU {self.fmu_path}: its binary computes other values than its modelDescription.xml says, where the "
                f"plant record that the XML holds matches model {plant.name}: {'; '.join(differ)}, at the probe "
                f"points of model/provenance.py. The XML was edited (value references swapped?) or belongs to "
                f"another build: {_export_again(plant, self.fmu_path)}")
        if differ:
            raise CosimError(
                f"FMU {self.fmu_path} has other equations than model {plant.name} as {source_folder(plant)} declares "
                f"it: {'; '.join(differ)}, at the probe points of model/provenance.py. Either the [plant] mapping "
                f"of {self.config.path} does not fit this FMU (start: the states, parameter_names, the order of "
                f"inputs), or it was exported from another plant: {_export_again(plant, self.fmu_path, foreign=True)}")
        return (f"and its equations{ps.probe_how} match the model's at {len(rows)} probe points (the state derivatives, "
                f"{len(outputs)} of the {len(plant.output_names)} outputs by the model's names, and the "
                f"{len(by_role)} mapped joint, motor, ball holder and spring torque variables"
                f"{self._springs_not_compared(refs)})")

    def payload_release(self):
        """A new `PayloadRelease` for one run (cosim/payload_release.py): the plan's payload leaves the plant at
        the release; None if the plan names none or [run] release_payload = false."""
        from .payload_release import PayloadRelease

        plan, cfg = self.plan, self.config
        if plan.payload is None or not cfg.release_payload:
            return None
        name = cfg.plant.get("parameter_names", {}).get(plan.payload["parameter"], plan.payload["parameter"])
        q_slice = self.layout["q"]

        def theta_of(y):    # for [run] release = "theta": the rule of metrics.release_state
            return float(self.kinematics.theta(y[None, q_slice], plan.psi)[0])
        return PayloadRelease(name, self.payload_mass(), cfg.release, plan.release_time, cfg.step, plan.theta_e,
                              theta_of)

    def _ball_mass(self) -> float | None:
        """[ball] mass in kg (the drag's): a number, or "plan": the mass of the payload that leaves the plant at the
        release, so that the ball that flies is the one that left the arm: the plan's payload parameter (the
        plant's m_tip) with the run's value, the plan's or the one a scenario sets or scales (`plant_parameters`).
        None where no drag uses it and the plan names no payload, or one of 0 kg (an arm of one's own without one
        had to give a mass that nothing used)."""
        mass, pay = self.config.ball["mass"], self.plan.payload
        if mass != "plan":
            return float(mass)
        run_mass = self.payload_mass()      # None where the plan names no payload
        if run_mass is not None and run_mass > 0:
            return run_mass
        if not self.config.ball.get("drag"):
            return None
        if pay is None:
            raise CosimError(f"{self.config.path}: [ball] mass = \"plan\" takes the ball's mass from the plan, but "
                             f"{self.plan.directory / 'plan.json'} release.payload names none: give the mass in kg for the drag")
        where = (f"{self.plan.directory / 'plan.json'} release.payload" if pay["mass"] == run_mass else
                 f"{self.config.scenario.table} ({pay['parameter']} = {run_mass:g})")
        raise CosimError(f"{self.config.path}: [ball] mass = \"plan\" takes the ball's mass from the plan, but "
                         f"{where} is 0 kg: give the mass in kg for the drag")

    def payload_mass(self) -> float | None:
        """The mass of the plan's payload in this run's plant (kg): the plan's, or the scenario's where it sets or
        scales that parameter; None if the plan names no payload."""
        pay = self.plan.payload
        if pay is None:
            return None
        name = pay["parameter"]
        # a plan.json whose parameters leave it out (a synthetic plan) runs the FMU with its declared default
        return float(self.plant_parameters().get(name, self.parameter_defaults[name]))

    def _link_of_motor(self, motor: str) -> str:
        """The link coordinate whose spring the motor drives: the link coordinate with no drive of its own."""
        undriven = [c for c in self.links if c not in self.drives]
        if len(undriven) != len(self.motors):
            raise CosimError(f"{self.config.path}: [controller] drive_coordinates must replace each elastic joint's link "
                             f"coordinate by its motor coordinate ({self.motors})")
        return undriven[self.motors.index(motor)]

    def _check_controller_joints(self) -> None:
        """CosimError unless [controller] describes the plant's joints: joint j of an elastic joint (the link its
        motor's spring acts on, eq. (5): the link angle that the motor's acceleration depends on) is driven by that
        motor and compliant, every other joint drives its own link and is not. A mismatch ran the controller on
        another robot: a NaN torque command that the saturation turned into a finite one, and a metrics.json that
        could not be written."""
        import casadi as ca

        pl, ctrl = self.plant, self.config.controller
        link_set = [c for c in self.links if c in pl.positions]
        if len(link_set) != len(self.links) or any(d not in pl.positions for d in self.drives):
            raise CosimError(f"{self.config.path}: [controller] link_coordinates {self.links} and drive_coordinates "
                             f"{self.drives} must name coordinates of {pl.name} ({', '.join(pl.positions)})")
        in_model_order = [c for c in pl.positions if c in self.links]
        if self.links != in_model_order:
            # the plan's q1..qn (and the FMU outputs [plant] q) are the links in the model's order (the planner's)
            raise CosimError(f"{self.config.path}: [controller] link_coordinates must list {pl.name}'s links in the "
                             f"model's order, which is the plan's (q1, q2, ...): {_toml_list(in_model_order)}, the "
                             f"config has {_toml_list(self.links)}")
        expected_drives = list(self.links)
        for motor in self.motors:
            acc = pl.xdot[pl.state_index(pl.velocities[pl.positions.index(motor)])]
            sprung = [c for c in self.links if ca.depends_on(acc, pl.x[pl.state_index(c)])]
            if len(sprung) == 1:
                expected_drives[self.links.index(sprung[0])] = motor
        expected_compliant = [d not in self.links for d in expected_drives]
        if list(self.drives) != expected_drives or list(ctrl["compliant"]) != expected_compliant:
            raise CosimError(
                f"{self.config.path}: [controller] does not match the joints of {pl.name}: with link_coordinates "
                f"{self.links}, its springs ask for drive_coordinates = {_toml_list(expected_drives)} and compliant = "
                f"{_toml_list(expected_compliant)} (the motor of an elastic joint drives it, eq. (5)), the config has "
                f"{_toml_list(self.drives)} and {_toml_list(ctrl['compliant'])}")

    # --- parameters and start state of the plant side ------------------------------
    def plant_parameters(self) -> dict[str, float]:
        """Plant-side parameter values by plant name: plan's values, then scenario friction/parameters/mismatch."""
        sc = self.config.scenario
        values = dict(self.plan.parameters)
        defaults = self.parameter_defaults
        for table, what in ((sc.friction, "friction"), (sc.parameters, "parameters"), (sc.mismatch, "mismatch")):
            unknown = [k for k in table if k not in defaults]
            if unknown:
                raise CosimError(f"{self.config.path}: {sc.table} {what} names {unknown} are not parameters "
                                 f"of {self.plant.name}")
        values.update(sc.friction)
        values.update(sc.parameters)
        for k, factor in sc.mismatch.items():
            values[k] = factor * values.get(k, defaults[k])
        bad = self.plant.out_of_range({k: v for k, v in values.items() if k in defaults})
        if bad:
            # a negative friction or mass (a mismatch factor below 0, a hand-edited plan) is not a plant: the FMU
            # would simulate it without complaint
            raise CosimError(f"{self.config.path}: {sc.table} with the plan's parameters gives "
                             f"{'; '.join(bad)} (the declarations in {self.plant.name}'s Modelica source)")
        return values

    def friction_feedforward(self) -> np.ndarray:
        """The torques that compensate the scenario's `friction_compensation` along the plan (samples x inputs;
        zero without it), added to the planned torques that the FRI client feeds forward."""
        sc, plan = self.config.scenario, self.plan
        if not sc.friction_compensation:
            return np.zeros_like(plan.tau)
        from model import ParameterRangeError

        try:
            return friction_compensation(self.plant, plan.parameters, sc.friction_compensation, self.links, plan.q,
                                         plan.dq, plan.motor_q, plan.motor_dq)
        except (KeyError, ParameterRangeError, RobotModelError) as exc:      # a name, a value, an undriven row
            raise CosimError(f"{self.config.path}: {sc.table} friction_compensation: {exc.args[0]}") from None

    def start_state(self, parameters: dict[str, float]) -> dict[str, float]:
        """Plant state at t = 0: the plan's first sample; a motor starting at rest sits at the plant's static equilibrium."""
        plan = self.plan
        x = {}
        for i, c in enumerate(self.links):
            x[c] = plan.q[0, i]
            x[self.plant.velocities[self.plant.positions.index(c)]] = plan.dq[0, i]
        at_rest = np.allclose(plan.dq[0], 0.0) and np.allclose(plan.motor_dq[0], 0.0)
        if at_rest and self.motors:
            true = build_robot_functions(self.plant, parameters, self.links, self.drives)
            gravity = np.array(true(plan.q[0])[0]).ravel()
        for j, c in enumerate(self.motors):
            x[c] = plan.motor_q[0, j]
            if at_rest:
                # equilibrium of this plant (Ks may differ from the plan's): spring holds G at the link
                x[c] = self._motor_equilibrium(parameters, j, gravity)
            x[self.plant.velocities[self.plant.positions.index(c)]] = plan.motor_dq[0, j]
        start_map = self._start_map()
        return {start_map[s]: float(v) for s, v in x.items()}

    def _start_map(self) -> dict[str, str]:
        """[plant] start: model state -> the FMU variable that sets its start; every state must have one."""
        start_map = self.config.plant.get("start", {})
        missing = [s for s in self.plant.state_names if s not in start_map]
        if missing:
            raise CosimError(f"{self.config.path}: [plant] start has no FMU variable for the states {missing}")
        return start_map

    def _motor_equilibrium(self, parameters, j, gravity) -> float:
        import casadi as ca

        plant = self.plant
        p = plant.parameter_vector(parameters)
        # solve r(q, 0, 0, u = gravity) = 0 for the motor angle (affine, see robot_model)
        q = ca.SX.sym("q", len(plant.positions))
        motor_idx = plant.positions.index(self.motors[j])
        r = plant.residual(q, ca.SX.zeros(q.shape), ca.SX.zeros(q.shape), gravity, p)
        qv = np.zeros(len(plant.positions))
        for i, c in enumerate(self.links):
            qv[plant.positions.index(c)] = self.plan.q[0, i]
        d = ca.SX.sym("d")
        qs = ca.vertcat(*[d if i == motor_idx else qv[i] for i in range(len(qv))])
        rr = ca.substitute(r, q, qs)
        f = ca.Function("f", [d], [rr])
        r0 = np.array(f(0.0)).ravel()
        r1 = np.array(f(1.0)).ravel()
        with np.errstate(invalid="ignore"):
            slope = r1 - r0
        k = int(np.argmax(np.abs(slope)))
        given_finite = all(np.isfinite(v) for v in parameters.values())
        if given_finite and (not np.all(np.isfinite(np.r_[r0, slope])) or abs(slope[k]) < 1e-9):
            # a spring of stiffness 0 (or none) holds no torque: no motor angle keeps the link at rest (the static
            # solve for the gravity torques is singular), and the division below gave a NaN start that the FMU
            # then refused as "wrist.delta = nan". A parameter that is not finite (a mismatch factor's product
            # overflowing) is left to the check of the FMU's values, which names it.
            sc = self.config.scenario
            raise CosimError(f"{self.config.path}: {sc.table}: the plan starts at rest, but in this "
                             f"scenario's plant no angle of the motor {self.motors[j]} holds the link at the plan's "
                             f"first pose (its equations do not depend on that angle: a spring stiffness of 0?); "
                             f"parameters given: {', '.join(f'{n} = {v:g}' for n, v in sorted(parameters.items())) or 'none'}")
        return float(-r0[k] / slope[k])

    def fmu_parameters(self, values: dict[str, float]) -> dict[str, float]:
        names = self.config.plant.get("parameter_names", {})
        out = {names.get(k, k): v for k, v in values.items()}
        out.update(self.config.plant.get("fmu_parameters", {}))
        return out

    # --- the run -------------------------------------------------------------------
    def release_window_end(self) -> float:
        """The latest time of the release: the plan's t_e, or with release = "theta" t_e + 0.05 s (room to
        reach theta_e late). After it the client holds the planned pose (PitchClient.reference)."""
        return self.plan.release_time + (0.05 if self.config.release == "theta" else 0.0)

    def hold_after(self) -> float:
        """From when the client holds a pose at rest (PitchClient.reference): the end of the plan's braking
        segment (braking.csv, at rest there), or without one the end of the release window."""
        return self.plan.braking_end if self.plan.braking_end is not None else self.release_window_end()

    def compliant_hold(self) -> bool:
        """Whether the client holds the compliant joints by their motors after the braking (PitchClient.motor_hold):
        [controller] compliant_hold, where a planned braking ends at rest."""
        return bool(self.config.controller["compliant_hold"] and self.plan.braking_end is not None)

    def time_after_release(self) -> float:
        """[run] extra_time in s; "braking": through the plan's braking segment and HOLD_AFTER_BRAKING_S of the
        hold after it, or for a plan without one STOP_WITHOUT_BRAKING_S of the hold of its release pose."""
        extra, plan = self.config.extra_time, self.plan
        if extra != "braking":
            return extra
        if plan.braking_end is None:     # counted from the hold's start (t_e + 0.05 s with release = "theta")
            return self.release_window_end() - plan.release_time + STOP_WITHOUT_BRAKING_S
        return plan.braking_end - plan.release_time + HOLD_AFTER_BRAKING_S

    def command_delay_ticks(self) -> int:
        """Ticks from a command's computation to the tick it acts in ([controller] delay_ticks + the scenario's
        extra_delay_ticks; cosim/loop.py step 5)."""
        return int(self.config.controller["delay_ticks"]) + self.config.scenario.extra_delay_ticks

    def n_ticks(self) -> int:
        t_end = max(self.plan.release_time + self.time_after_release(), self.release_window_end())
        return int(math.ceil(t_end / self.config.step - 1e-9))

    def _transport_spec(self):
        return transport_spec(self.config)

    @property
    def transport_used(self) -> str:
        """The transport as metrics.json and the CLI name it: a [bus] table takes a transport of "none" onto its
        bus, so this is its kind (and channel), not the --transport value."""
        spec = self._transport_spec()
        if spec == "none":
            return "none"
        from .can_bus import parse_spec

        used = parse_spec(spec)
        return used["kind"] + (f":{used['channel']}" if used.get("channel") else "") + (
            f":{used['replay']}" if used["kind"] == "replay" else "")

    def make_transport(self, n_ticks: int):
        """The controller/plant exchange: direct calls, or a CAN bus (cosim/can_bus.py).

        The [bus] table of the config gives the bus settings; --transport (cfg.transport) picks
        the interface and overrides the table's kind; --can-log (self.can_log) the traffic log.
        """
        cfg, sc = self.config, self.config.scenario
        log_path = getattr(self, "can_log", None)
        spec = self._transport_spec()
        if spec == "none" and log_path is None:     # a log with "none" goes to make_transport, which refuses it
            from .transport import DirectTransport

            inner = DirectTransport()
        else:
            from .can_bus import TransportConfigError, make_transport, parse_spec

            faults = sc.bus_faults if (sc.bus_faults and (cfg.transport != "none" or cfg.bus)) else None
            if parse_spec(spec)["kind"] == "replay":
                # the settings the log was recorded with, which a replay was refused under: the scenario's bus
                # faults are in the log already, and a [bus] table's log, interface and timing are the recording's
                faults = None
                if isinstance(spec, dict):
                    spec = {k: v for k, v in spec.items() if k in ("kind", "replay", "dbc")}
            try:
                inner = make_transport(spec, self.n, faults=faults, log_path=log_path)
            except TransportConfigError:
                raise
            except Exception as exc:    # noqa: BLE001 - nothing has run yet: the bus settings are what is wrong
                # a replay log that is missing, empty or not a log, a log where none can be written, a [bus] dbc
                # or bus_kwargs python-can cannot use: they failed the run (exit 3, a .failed folder)
                raise TransportConfigError(f"the CAN transport {self.transport_used} cannot be set up: "
                                           f"{type(exc).__name__}: {exc}") from exc
        if sc.command_loss_rate > 0 or sc.status_loss_rate > 0:
            return LossyTransport(inner, n_ticks, sc.command_loss_rate, sc.status_loss_rate, seed=sc.seed)
        return inner

    def run(self) -> RunResult:
        if self.closed:     # the FMU's instance is gone: run() failed inside fmpy ('NoneType' ... setReal)
            raise CosimError(f"this session of {self.fmu_path} was closed: make a new CosimSession to run again")
        cfg, sc, plan = self.config, self.config.scenario, self.plan
        h = cfg.step
        n_ticks = self.n_ticks()
        params = self.plant_parameters()
        # the run's plant's joints (a scenario may change a link): the floor and ball clearances (cosim/metrics.py)
        self.run_kinematics = ChainKinematics(self.plant, params)
        self.plant_side.reset(self.fmu_parameters(params), self.start_state(params))
        ctrl = cfg.controller
        law = JointImpedanceLaw(self.robot_model, plan.limits.tau_max)
        tau_ff = plan.tau + self.friction_feedforward()    # the planned torques, plus a scenario's friction compensation
        hold_after = self.hold_after()
        client = PitchClient(self.robot_model, plan.t, plan.q, plan.dq, tau_ff, n_ticks, h, ctrl["stiffness"],
                             ctrl["damping_ratio"], ctrl["compliant"], ctrl["feedforward"], ctrl["lookahead_ticks"],
                             hold_after=hold_after, hold_model=self.hold_model, hold_compliant=self.compliant_hold())
        sensors = JointSensors(self.n, n_ticks, sc.encoder_resolution, sc.encoder_noise, sc.velocity_noise, sc.seed)
        transport = self.make_transport(n_ticks)
        lim = plan.limits
        q_bound = np.maximum(np.abs(lim.q_min), np.abs(lim.q_max)) + math.pi  # far outside any joint range
        dq_bound = 10.0 * lim.dq_max
        delay = self.command_delay_ticks()
        progress = cfg.progress and n_ticks >= 5000
        self.loop_used = "python"
        stopped_early = None        # why the time after the release ended before its end, if it did
        release = self.payload_release()
        try:
            if self._fast_loop_applies(transport):
                from .fast_loop import controller_tick_function, run_fast_loop

                self.loop_used = "compiled"
                spring = self.layout["spring"]
                tick_fn = controller_tick_function(
                    self.robot_model.function, self.n, len(self.output_names), ctrl["stiffness"], ctrl["damping_ratio"],
                    ctrl["compliant"], ctrl["feedforward"], plan.limits.tau_max, sc.encoder_resolution,
                    client.hold_gains, {j: spring.start + i for i, j in enumerate(self.elastic_joints)}, h)
                log = run_fast_loop(self.plant_side, tick_fn,
                                    np.hstack([client.q_ref, client.dq_ref, client.tau_ref, client.holding[:, None]]),
                                    np.hstack([sensors._nq, sensors._ndq]), n_ticks, h, delay, plan.tau[0], self.n,
                                    (q_bound, dq_bound), progress=progress, release=release)
            else:
                log = run_loop(self.plant_side, law, client, transport, sensors, n_ticks, h, delay, plan.tau[0], self.n,
                               self.elastic_joints, self.layout["spring"], (q_bound, dq_bound), progress=progress,
                               release=release)
        except SimulationDiverged as exc:
            # the arm after the release ([run] extra_time) leaving its range by far ends the simulation there, not
            # the run: the pitch is done, and no braking is planned (a free-spinning wrist failed 1.5 s runs)
            log = getattr(exc, "partial_log", None)
            if log is None or self.time_after_release() <= 0 or log.ticks * h <= hold_after:
                getattr(transport, "abort", transport.close)()
                raise
            stopped_early = str(exc)
        except BaseException:
            # a failed run must not replace an earlier traffic log with a partial one
            getattr(transport, "abort", transport.close)()
            raise
        transport.close()  # before stats(): the Stopped heartbeats that close() sends are traffic it counts
        transport_stats = transport.stats()
        t = np.arange(log.ticks + 1) * h
        q_ref, dq_ref = client.reference(plan.q, plan.dq, t)
        motor_q_ref, motor_dq_ref = client.reference(plan.motor_q, plan.motor_dq, t)
        ref = {"q": q_ref, "dq": dq_ref, "motor_q": motor_q_ref, "motor_dq": motor_dq_ref,
               "tau": client.torque_reference(plan.tau, t)}
        from .metrics import compute_metrics, release_state

        payload = release.summary() if release is not None else None
        release = release_state(self, log, t)
        metrics = compute_metrics(self, log, t, ref, release, transport_stats, params, stopped_early, payload)
        commanded = {"q": client.q_ref, "dq": client.dq_ref, "tau": client.tau_ref, "holding": client.holding}
        return RunResult(cfg, plan, log, t, ref, release, metrics, self.output_names, self.layout, params, commanded)

    def _fast_loop_applies(self, transport) -> bool:
        """The compiled-tick loop (cosim/fast_loop.py) runs the same controller; it needs direct calls."""
        from .native import compiler
        from .transport import DirectTransport

        if self.config.loop == "python" or type(transport) is not DirectTransport or compiler() is None:
            return False
        return self.plant_side.raw_calls() is not None

    def close(self):
        self.closed = True
        self.plant_side.close()


# --- writing results -------------------------------------------------------------------
def cosim_table(result: RunResult) -> pd.DataFrame:
    """The 1 kHz log (cosim.csv): one row per tick t_0..t_N."""
    log, L, n, m = result.log, result.layout, result.plan.n_joints, result.plan.motor_q.shape[1]
    N = log.ticks
    y = log.y[: N + 1]

    def ext(a):  # per-tick arrays have N rows; repeat the last for the final sample t_N
        return np.vstack([a, a[-1:]]) if len(a) else np.zeros((N + 1, a.shape[1]))

    cols = {"t": result.t[: N + 1]}
    for i in range(n):
        cols[f"q{i + 1}_ref"] = result.ref["q"][: N + 1, i]
        cols[f"q{i + 1}"] = y[:, L["q"]][:, i]
        cols[f"q{i + 1}_msr"] = ext(log.q_msr)[:, i]
        cols[f"dq{i + 1}_ref"] = result.ref["dq"][: N + 1, i]
        cols[f"dq{i + 1}"] = y[:, L["dq"]][:, i]
        cols[f"dq{i + 1}_msr"] = ext(log.dq_msr)[:, i]
    for j in range(m):
        jid = result.metrics["elastic_joints"][j]
        cols[f"delta{jid}_ref"] = result.ref["motor_q"][: N + 1, j]
        cols[f"delta{jid}"] = y[:, L["motor_q"]][:, j]
        cols[f"ddelta{jid}_ref"] = result.ref["motor_dq"][: N + 1, j]
        cols[f"ddelta{jid}"] = y[:, L["motor_dq"]][:, j]
    for i in range(n):
        cols[f"tau{i + 1}_ref"] = result.ref["tau"][: N + 1, i]
        cols[f"tau{i + 1}_cmd_raw"] = ext(log.tau_raw)[:, i]
        cols[f"tau{i + 1}_cmd"] = ext(log.tau_cmd)[:, i]
        cols[f"tau{i + 1}_applied"] = ext(log.tau_applied)[:, i]
    for j in range(m):
        cols[f"tau_s{result.metrics['elastic_joints'][j]}"] = y[:, L["spring"]][:, j]
    for k, name in enumerate(("x", "z", "xd", "zd")):
        cols[name] = y[:, L["ee"]][:, k]
    cols["command_lost"] = np.append(log.command_lost, False).astype(int) if N else np.zeros(1, int)
    cols["status_lost"] = np.append(log.status_lost, False).astype(int) if N else np.zeros(1, int)
    return pd.DataFrame(cols)


RUN_FILES = ("cosim.csv", "metrics.json", "fig4_joints.png", "fig3_flight.png", "report.md",  # write_run
             "fri_reference.csv")     # where [controller] kuka_axes is set
FAILED_FILES = ("FAILED", "error.txt", "cosim_partial.csv")                                   # write_failed


def write_run(result: RunResult, out_dir: str | Path) -> Path:
    from .figures import figure_flight, figure_joints
    from .report import checks, write_report

    out_dir = Path(out_dir)
    with atomic_directory(out_dir, RUN_FILES) as tmp:
        cosim_table(result).to_csv(tmp / "cosim.csv", index=False, float_format="%.10g")
        (tmp / "metrics.json").write_text(json.dumps(result.metrics, indent=2, allow_nan=False))
        figure_joints(result, tmp / "fig4_joints.png")
        figure_flight(result, tmp / "fig3_flight.png")
        write_report(result, tmp / "report.md")
        ctrl = result.config.controller
        if ctrl.get("kuka_axes") and result.commanded and not checks(result.metrics):
            # only for a run that passed its checks: the reference a real arm's client would play, validated
            from .kuka_joints import fri_reference_table

            c = result.commanded
            fri_reference_table(np.arange(len(c["q"])) * result.config.step, c["q"], c["dq"], c["tau"], c["holding"], ctrl["stiffness"],
                                ctrl["damping_ratio"], ctrl["compliant"]).to_csv(
                tmp / "fri_reference.csv", index=False, float_format="%.10g")
    # a failed attempt's partial log next to it is superseded by this run: left there, it read as this folder's
    # latest state (the CLI checked before the run that it holds only a failed run's files)
    failed = failed_dir(out_dir)
    if failed.is_dir() and not failed.is_symlink() and {e.name for e in failed.iterdir()} <= set(FAILED_FILES):
        shutil.rmtree(failed, ignore_errors=True)
    return out_dir


def failed_dir(out_dir: str | Path) -> Path:
    """<out_dir>.failed: where a failed run's partial log goes (write_failed)."""
    out_dir = Path(out_dir)
    return out_dir.parent / f"{out_dir.name}.failed"


def write_failed(out_dir: str | Path, error: BaseException, partial: dict | None = None) -> Path:
    """Keep a failed run's partial log and message in <out_dir>.failed/ (FAILED marker); <out_dir> is untouched."""
    failed = failed_dir(out_dir)
    with atomic_directory(failed, FAILED_FILES) as tmp:
        (tmp / "FAILED").write_text(f"{type(error).__name__}: {error}\n")
        (tmp / "error.txt").write_text("".join(traceback.format_exception(error)))
        if partial is not None:
            pd.DataFrame(partial).to_csv(tmp / "cosim_partial.csv", index=False, float_format="%.10g")
    return failed


def partial_table(session: CosimSession, log: LoopLog) -> dict:
    """Columns of a failed run's partial log (no reference: only what was simulated)."""
    k = log.ticks
    cols = {"t": np.arange(k + 1) * session.config.step}
    for j, name in enumerate(session.output_names):
        cols[name] = log.y[: k + 1, j]
    for i in range(session.n):
        cols[f"tau{i + 1}_applied"] = np.append(log.tau_applied[:, i], np.nan) if k else np.full(1, np.nan)
    return cols
