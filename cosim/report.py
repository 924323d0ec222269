"""report.md of a run: the summary table, the limit violations and the figures. Input: RunResult."""
from __future__ import annotations

import math


# what the "checks" row holds a run to: the landing within 1 % of the planned distance (the planner's own target,
# issue 3), no limit exceeded at any tick, before the release or after it, and every joint within 1 deg of its
# reference, and so every motor (the nominal run: 0.005 deg before the release, 0.014 deg after it); after the
# release, the arm not back to the ball once it left (metrics.ball_clearance), and the time after the release
# simulated to its end (not stopped early by an arm far outside its range)
DISTANCE_CHECK_REL = 0.01
TRACKING_CHECK_DEG = 1.0


def link_name(clearance: dict) -> str:
    """The link of metrics.ball_clearance's back_link in words: link k joins joint k to joint k + 1, the last one
    ends at the ball holder."""
    k, n = clearance["back_link"], clearance.get("links")
    return f"link {k}, joint {k} to " + ("the ball holder" if n is not None and k == n else f"joint {k + 1}"
                                         if n is not None else "the next joint or the ball holder")


def violation_spans(m: dict) -> list[tuple[str, dict]]:
    """(span, limit_violations) of a run's metrics: before the release (the tick after it included), and after it
    where time after it was simulated."""
    spans = [("before the release", m["limit_violations"])]
    if m.get("after_release"):
        spans.append(("after it", m["after_release"]["limit_violations"]))
    return spans


def tracking_spans(m: dict) -> list[tuple[str, dict[str, float]]]:
    """(span, {joint or motor: largest distance from its reference, deg}) of a run's metrics, as violation_spans.
    Before the release the motors' errors are kept apart from the joints' (metrics.json max_motor_error_rad);
    after it they are in one table."""
    before = {**m["max_tracking_error_deg"],
              **{k: math.degrees(v) for k, v in (m.get("max_motor_error_rad") or {}).items()}}
    spans = [("before the release", before)]
    if (m.get("after_release") or {}).get("max_tracking_error_deg"):
        spans.append(("after it", m["after_release"]["max_tracking_error_deg"]))
    return spans


# what each failed check is about (failed_checks' first element)
CHECK_KINDS = ("landing", "floor", "stopped", "ball", "limits", "tracking")


def failed_checks(m: dict) -> list[tuple[str, str]]:
    """The checks a run failed, as (kind of CHECK_KINDS, what in words); empty: it passed them all."""
    failed = []
    if abs(m["distance_error_rel"]) > DISTANCE_CHECK_REL:
        failed.append(("landing", f"the landing is {100 * m['distance_error_rel']:+.2f} % off the planned distance "
                                  f"(more than {100 * DISTANCE_CHECK_REL:g} %)"))
    if m.get("release_below_floor"):
        failed.append(("floor", "the ball holder was below the floor at the release"))
    if m.get("stopped_early"):     # the arm left its range by far after the release: no pitch to trust
        failed.append(("stopped", f"the simulation after the release stopped early: {m['stopped_early']}"))
    back = m.get("ball_clearance") or {}
    if back.get("comes_back"):
        failed.append(("ball", f"the arm comes back to the ball after the release: within "
                               f"{1e3 * back['contact_m']:g} mm of its centre from {back['back_at_s']:.3f} s after the "
                               f"release on, {1e3 * back['back_min_m']:.0f} mm at the closest ({link_name(back)})"))
    for span, viol in violation_spans(m):
        over = [f"{v['count']} {k}" for k, v in viol.items() if v["count"]]
        if over:
            failed.append(("limits", f"samples over a limit {span}: {', '.join(over)}"))
    for span, errors in tracking_spans(m):
        far = [f"{k} {v:.2f} deg" for k, v in errors.items() if v > TRACKING_CHECK_DEG]
        if far:
            failed.append(("tracking", f"more than {TRACKING_CHECK_DEG:g} deg from the reference {span}: "
                                       f"{', '.join(far)}"))
    return failed


def checks(m: dict) -> list[str]:
    """The checks a run failed, in words (empty: it passed them all): the go/no-go summary of report.md."""
    return [text for _, text in failed_checks(m)]


def summary_rows(m: dict) -> list[tuple[str, str]]:
    """(quantity, value) rows shared by report.md and the CLI's summary table."""
    failed = checks(m)
    rows = [
        ("checks", f"passed: the landing within {100 * DISTANCE_CHECK_REL:g} % of the planned distance, no limit "
                   f"exceeded, every joint and motor within {TRACKING_CHECK_DEG:g} deg of its reference"
                   + (" (after the release too)" if m.get("after_release") else "")
                   + (", the arm not back to the ball once it left" if (m.get("ball_clearance") or {}).get(
                       "left_after_s") is not None else "") if not failed else
                   "FAILED: " + "; ".join(failed)),
        ("scenario", f"{m['scenario']} (seed {m['seed']})"),
        ("plant FMU", f"{m['fmu_kind']}, integrator {m['integrator']}" + (f", {m['substeps']} sub-steps" if m.get("substeps") else "")
         + (f", relative tolerance {m['cvode_rtol']:g}" if m.get("cvode_rtol") else "")),
        ("transport", m["transport"]),
        # the Modelica source read, and whether the plan and the FMU were made from it (cosim/run.py)
        *([("plant source", f"{m['plant_source']['modelica']} (plan: {m['plant_source']['plan']}; FMU: "
                            f"{m['plant_source']['fmu']})"),
           ("plan files", m["plant_source"].get("plan_files", "-"))] if m.get("plant_source") else []),
        ("planned distance", f"{m['planned_distance_m']:.4f} m"),
        *([("planned release, same ball model", f"{m['planned_distance_same_ball_model_m']:.4f} m")]
          if m['planned_distance_same_ball_model_m'] != m['planned_distance_m'] else []),
        ("co-simulated distance", f"{m['cosim_distance_m']:.4f} m"),
        ("distance error", f"{100 * m['distance_error_rel']:+.3f} %"),
        # [run] release: at the plan's t_e, or when theta reaches the plan's theta_e
        ("release time", f"{m['release_time_s']:.4f} s ("
                         + ("at the planned t_e" if m["release_mode"] == "time" else
                            "when theta reached theta_e" if m["release_mode"] == "theta" else m["release_mode"]) + ")"),
        ("release speed error", f"{100 * m['release_speed_error_rel']:+.3f} %"),
        ("release angle", "planned {:.2f} deg, co-simulated {:.2f} deg".format(
            *(math.degrees(math.atan2(s["zd"], s["xd"])) for s in (m["release_state_planned"], m["release_state_cosim"])))),
        # what a gripper opening a few ms off the release instant would cost
        *([("release timing", "landing " + ", ".join(f"{100 * v:+.2f} % if released {k.lstrip('+-')} "
                                                     f"{'early' if k.startswith('-') else 'late'}"
                                                     for k, v in m["release_timing_rel"].items())
            + " (the co-simulated ball holder's path; the gripper's latency is not modelled)")]
          if m.get("release_timing_rel") else []),
    ]
    clearance = m.get("ball_clearance")
    if clearance:       # how the arm and the ball part (metrics.ball_clearance)
        r = (f"{1e3 * clearance['contact_m']:g} mm from the links' centre lines: the ball's radius and the arm's "
             "half-width, [ball] radius + arm_radius")
        if clearance["left_after_s"] is None:
            text = (f"not checked: the ball is still within {r}, of the arm when the time simulated after the "
                    f"release ends ({clearance['simulated_s']:.3f} s)")
        else:
            text = f"the ball leaves the arm ({r}) {1e3 * clearance['left_after_s']:.0f} ms after the release; "
            text += (f"the arm comes back to it, within {1e3 * clearance['back_min_m']:.0f} mm ({link_name(clearance)}, "
                     f"from {clearance['back_at_s']:.3f} s after the release)"
                     if clearance["comes_back"] else
                     f"the arm does not come back to it ({clearance['simulated_s']:.3f} s simulated after the release)")
        rows.append(("ball clearance", text))
    if (m.get("controller") or {}).get("kuka_axes"):     # [controller] kuka_axes: cosim/run.py write_run
        rows.append(("FRI reference", "fri_reference.csv: the client's reference in the LWR4+ axes "
                                      f"({', '.join(m['controller']['kuka_axes'])})" if not failed else
                     "fri_reference.csv not written: the run failed its checks"))
    changed = m.get("plant_changed_by_scenario")
    if changed:     # the scenario's friction, mismatch and parameters: the plant the run had, not the planned one
        rows.append(("plant changed by the scenario", ", ".join(f"{k} {a:g} -> {b:g}" for k, (a, b) in changed.items())))
    if m.get("friction_compensation"):
        rows.append(("friction compensated by the controller", ", ".join(
            f"{k} {v:g}" for k, v in m["friction_compensation"].items())))
    pay = m.get("payload")
    if pay and pay.get("released_at_s") is not None:    # the ball left the plant (cosim/payload_release.py)
        rows.append(("ball left the plant", f"at {pay['released_at_s']:.4f} s ({pay['parameter']} "
                                            f"{pay['mass']:g} kg -> 0)"))
    for j, v in m["max_tracking_error_deg"].items():
        rows.append((f"max tracking error {j}", f"{v:.4f} deg (rms {math.degrees(m['rms_tracking_error_rad'][j]):.4f} deg)"))
    dev = m["vhc_deviation_rad"]
    vhc = {k: v for k, v in dev.items() if k[0] in "qd" and k != "samples"}
    # said also when it is not measured (a hand-edited plan), rather than a row that is silently missing
    rows.append(("max distance from the VHC",
                 ", ".join(f"{k} {math.degrees(v):.3f} deg" for k, v in vhc.items()) if vhc else
                 "not measured: theta does not increase strictly along the plan's swing, so it defines no VHC "
                 "(eq. (7a))" if dev.get("theta_range_m") is None else
                 "not measured: no co-simulated sample within the theta range of the plan's swing"))
    viol = m["limit_violations"]
    rows.append(("limit violations", ", ".join(f"{k} {v['count']}" for k, v in viol.items())))
    checked = m.get("velocity_limits_checked") or {}
    if "spring" in str(checked.get("compliant_rule")):  # a link faster than the config's LWR4+ limit, by design
        rows.append(("velocity limits checked", "plan.json's: " + ", ".join(
            f"{j} {math.degrees(v):.1f} deg/s" for j, v in checked["qd_max_rad_s"].items())
            + f" (the compliant link's {checked['compliant_rule']}: a spring faster than its motor by design, as of a "
                 "variable-stiffness actuator, not a fixed joint limit)"))
    after = m.get("after_release")
    if after:   # [run] extra_time: the braking segment (or the hold) after the throw
        how = "planned braking to rest" if after.get("braking_planned") else "hold, no braking planned"
        rows.append(("after the release", f"{after['simulated_s']:.3f} s ({how}): " + ", ".join(
            f"{k} {v['count']}" for k, v in after["limit_violations"].items())
            + (f"; the simulation stopped early: {after['stopped_early']}" if after.get("stopped_early") else "")))
        if after.get("max_tracking_error_deg"):
            rows.append(("tracking after the release", ", ".join(
                f"{k} {v:.3f} deg" for k, v in after["max_tracking_error_deg"].items())))
    elif not (m.get("braking") or {}).get("planned", True):     # a plan that ends at its release, run to it alone
        why = ("[run] extra_time = 0" if not m.get("time_after_release_s") else
               f"the simulation stopped early: {m['stopped_early']}" if m.get("stopped_early") else
               "the run ended within one tick of the release")
        rows.append(("after the release", f"not simulated ({why}), and the plan has no braking"))
    # over the whole run; with time after the release, how many of them before it (the span of "limit violations")
    split = "commands_lost_before_release" in m and (m["commands_lost_before_release"], m["status_lost_before_release"]) \
        != (m["commands_lost"], m["status_lost"])
    rows.append(("lost packets", f"commands {m['commands_lost']}"
                 + (f" ({m['commands_lost_before_release']} before the release)" if split else "")
                 + f", status {m['status_lost']}"
                 + (f" ({m['status_lost_before_release']} before the release)" if split else "")))
    ts = m.get("transport_stats") or {}
    if "frames_compared" in ts:     # a replay: how the replayed controller's commands compare with the log's
        rows.append(("replay of the log", f"{ts['frames_compared']} command frames compared, {ts['frames_mismatched']} "
                                          f"differ, {ts['frames_uncomparable']} uncomparable, "
                                          f"{ts['ticks_without_log']} ticks without a log"
                                          + (f"; not checked: {ts['unchecked']}" if ts.get("unchecked") else "")))
        # what the other rows are of: the controller saw the log's status, the plant took its live commands
        rows.append(("replay's other figures", "of this run's plant under the commands the replayed controller "
                                               "computed from the log's status: neither the recorded run nor a "
                                               "co-simulation of its own"))
    rows.append(("real-time factor", f"{m['realtime_factor']:.1f} x" if m["realtime_factor"] else "n/a"))
    return rows


VIOLATION_UNITS = {"position": "rad", "velocity": "rad/s", "torque": "N.m", "torque_rate": "N.m/s",
                   "motor_position": "rad", "motor_velocity": "rad/s", "height": "m"}


def _violation_table(violations: dict) -> list[str]:
    """Markdown rows: per kind of limit, the samples over it and the worst excess, in SI units and in % of the limit."""
    rows = ["| kind | count | worst excess | worst excess, % of the limit | joint |", "|---|---|---|---|---|"]
    for kind, v in violations.items():
        rel = v.get("worst_excess_of_limit", 0.0)
        rows.append(f"| {kind} | {v['count']} | {v['worst_excess']:.4g} {VIOLATION_UNITS.get(kind, '')} | "
                    f"{100 * rel:.3g} % | {v['worst_joint'] or '-'} |" if kind != "height" else  # z_min: no % of it
                    f"| {kind} | {v['count']} | {v['worst_excess']:.4g} m below z_min | - | {v['worst_joint'] or '-'} |")
    return rows


def _closest_table(run: dict, plan: dict, plan_rate: float) -> list[str]:
    """Markdown rows: per kind of limit and joint, the peak use of the limit (|v| / limit; for positions
    |q - mid-range| / half-range) and the least margin to it, in the run and in the plan's own samples."""
    def cell(closest: dict, kind: str) -> str:
        unit = VIOLATION_UNITS.get(kind, "")
        return ", ".join(f"{j} {100 * c['use_of_limit']:.1f} % ({c['margin']:.4g} {unit})"
                         for j, c in closest.items()) or "-"

    rows = [f"| kind | co-simulation: use of the limit (margin) | plan, {plan_rate:g} Hz: use of the limit (margin) |",
            "|---|---|---|"]
    for kind, v in run.items():
        rows.append(f"| {kind} | {cell(v.get('closest', {}), kind)} | {cell(plan.get(kind, {}).get('closest', {}), kind)} |")
    return rows


def write_report(result, path) -> None:
    m = result.metrics
    lines = [f"# Co-simulation of the planned pitch: scenario `{m['scenario']}`", "",
             m.get("scenario_description", ""), "",
             "| quantity | value |", "|---|---|"]
    lines += [f"| {a} | {b} |" for a, b in summary_rows(m)]
    lines += ["", "## Limit violations until the release, the tick after it included (samples over the limit, worst "
              "excess; after the release: its own section below)", ""] + _violation_table(m["limit_violations"])
    lines += ["", f"The plan's own samples ({m['plan_sample_rate_hz']:g} Hz) against the same limits, over the same span:", ""]
    lines += _violation_table(m.get("limit_violations_of_the_plan", {}))
    lines += ["", "`torque` counts commanded torques clipped at the joint's limit (the applied torque never exceeds it).", "",
              "## How close each joint came to its limits (until the release, the tick after it included)", ""]
    lines += _closest_table(m["limit_violations"], m.get("limit_violations_of_the_plan", {}), m["plan_sample_rate_hz"])
    lines += ["", "100 % is at the limit; a negative margin is over it. For positions, the use is the distance from "
              "the middle of the range over half the range.", ""]
    after = m.get("after_release")
    if after:
        if after.get("braking_planned"):
            what = (f"The plan's braking segment (braking.csv), played by the client, is planned to bring the arm to "
                    f"rest at {after['hold_after_s']:.4f} s; from then the client holds that pose (velocity reference 0, feed-forward its static gravity "
                    "torque)" + (", the compliant joint by its motor, where it is then." if after.get("compliant_hold")
                                 else "; the compliant joint stays in pure torque mode ([controller] compliant_hold "
                                      "= false), not held."))
        else:
            what = (f"No braking is planned: from {after['hold_after_s']:.4f} s the client holds the planned pose there "
                    "(velocity reference 0, feed-forward its static gravity torque), and the compliant joint, at "
                    "stiffness 0, is not held.")
        lines += ["## After the release" + ("" if after.get("braking_planned") else " (not part of the plan)"), "",
                  f"{after['simulated_s']:.3f} s simulated after the release. " + what
                  + (f" The simulation stopped early: {after['stopped_early']}." if after.get("stopped_early") else "")
                  + " Limits exceeded in that time:", ""] + _violation_table(after["limit_violations"]) + [""]
    lines += [
              "## Figures", "",
              "Joint angles, velocities and torques, reference against co-simulation (paper Fig. 4):", "",
              "![joints](fig4_joints.png)", "",
              "Planned and co-simulated ball flight (paper Fig. 3):", "", "![flight](fig3_flight.png)", "",
              f"Data: `cosim.csv` (log at every {m['step_s'] * 1e3:g} ms tick), `metrics.json` (all metrics).", ""]
    path.write_text("\n".join(lines))
