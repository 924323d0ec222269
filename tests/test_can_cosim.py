"""The co-simulation master (cosim/run.py) over the CAN transports of cosim/can_bus.py.

Plan: cosim/synthetic_plan.py's short stand-in pitch (test_cosim_support.synthetic_plan_dir; the
planner's own plan is used by tests/test_cosim.py); plant: the FMI 2.0 CS FMU (fixture `fmu_paths`).

Bound on |d_virtual - d_direct| (the landing distance over the virtual bus against direct calls),
derived from the DBC quantisation:
  1. On the bus every transported value is rounded to its signal's LSB: the error is at most
     half an LSB per value and tick (DBC comments; JointFrameCodec.quantisation()).
  2. Both rounding errors act on the plant as joint torque errors. The command's errors enter the
     robot's impedance law tau_cmd = k (q_ref - q_msr) - d dq_msr + G + tau_add directly:
        e_cmd_j = dtau_add + k_j dq_ref + |k_j - Q(k_j)| |q_ref - q_msr|max + |d(xi_j) - d(Q(xi_j))| |dq|max
     (k and xi of this config are exact on the bus, so the last two terms vanish). The status's
     errors enter through the FRI client's tau_add (G(q_msr), d(m(q_msr)), d dq_msr):
        e_st_j = max over the run of sum_i |dtau_add_j/dq_msr_i| dq_i + |dtau_add_j/ddq_msr_i| ddq_i
     with the partial derivatives of the real client taken by central differences along the direct run.
  3. The landing distance responds to a torque error w_j(t) on joint j through a kernel g_j(t):
     |dd| <= sum_j e_j integral |g_j| dt. The integral is measured on the direct transport with a
     small torque bias b on joint j in each of W windows: integral |g_j| ~ sum_w |dd_jw| / b.
  4. Bound = 2 sum_j (e_cmd_j + e_st_j) sum_w |dd_jw| / b. The factor 2 covers sign changes of
     g_j inside a window and the linearisation (b = 0.01 N.m is ~1000 x the rounding errors and
     still in the linear range; checked by the +b/-b symmetry below).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import cosim.run as run_module
from cosim.can_bus import CanTransport
from cosim.can_codec import JointFrameCodec
from cosim.config import load_config
from cosim.run import CosimSession, write_run
from test_cosim_support import ROOT, synthetic_plan_dir
from cosim.transport import DirectTransport, JointCommand, JointStatus

CONFIG = ROOT / "cosim" / "configs" / "default.toml"
WINDOWS = 10
BIAS = 0.01  # N.m


def _session(fmu, transport="none"):
    cfg = load_config(CONFIG, scenario="nominal", transport=transport, integrator="fmu")
    cfg.progress, cfg.loop = False, "python"  # the same Python loop for every transport
    return CosimSession(cfg, synthetic_plan_dir(), fmu)


class BiasedTransport(DirectTransport):
    """Direct calls, with `bias` N.m added to joint j's tau_add over ticks [k0, k1)."""

    def __init__(self, j, k0, k1, bias):
        super().__init__()
        self.j, self.k0, self.k1, self.bias = j, k0, k1, bias

    def exchange_command(self, tick, t, command):
        if self.k0 <= tick < self.k1:
            tau = command.tau_add.copy()
            tau[self.j] += self.bias
            command = JointCommand(command.seq, command.q_ref, command.stiffness, command.damping, tau)
        return super().exchange_command(tick, t, command)


@pytest.fixture(scope="session")
def can_session(fmu_paths):
    s = _session(fmu_paths["cs"])
    yield s
    s.close()


def _run_with(session, transport):
    session.make_transport = lambda n_ticks: transport
    try:
        return session.run()
    finally:
        del session.make_transport


@pytest.fixture(scope="session")
def direct_and_virtual(can_session):
    clients = []
    original = run_module.PitchClient

    class Capturing(original):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            clients.append(self)
    run_module.PitchClient = Capturing
    try:
        direct = _run_with(can_session, DirectTransport())
    finally:
        run_module.PitchClient = original
    virtual = _run_with(can_session, CanTransport(can_session.n))
    return direct, virtual, clients[0]


def _status_torque_error(client, log, quant, stride=5):
    """e_st_j: worst-case change of the client's tau_add from the status rounding, along the run."""
    n = log.q_msr.shape[1]
    worst = np.zeros(n)
    for k in range(0, log.q_msr.shape[0], stride):
        q, dq = log.q_msr[k].copy(), log.dq_msr[k].copy()
        total = np.zeros(n)
        for i in range(n):
            for field, x, h, lsb in (("q", q, 1e-6, quant["status.q_msr"]), ("dq", dq, 1e-4, quant["status.dq_msr"])):
                xp, xm = x.copy(), x.copy()
                xp[i] += h
                xm[i] -= h
                qp, qm = (xp, xm) if field == "q" else (q.copy(), q.copy())
                dp, dm = (dq.copy(), dq.copy()) if field == "q" else (xp, xm)
                tp = client.command(k, JointStatus(k, qp, dp, np.zeros(n))).tau_add
                tm = client.command(k, JointStatus(k, qm, dm, np.zeros(n))).tau_add
                total += np.abs(tp - tm) / (2 * h) * lsb
        worst = np.maximum(worst, total)
    return worst


@pytest.fixture(scope="session")
def quantisation_bound(can_session, direct_and_virtual):
    direct, _, client = direct_and_virtual
    d0 = direct.metrics["cosim_distance_m"]
    codec = JointFrameCodec(can_session.n)
    quant = codec.quantisation()
    ctrl = can_session.config.controller
    k = np.asarray(ctrl["stiffness"], float)
    xi = np.asarray(ctrl["damping_ratio"], float)
    # the configured k and xi after the bus (decoded exactly as the plant sees them)
    cmd = JointCommand(0, np.zeros(can_session.n), k, xi, np.zeros(can_session.n))
    dec = [codec.decode_command_frame(f)[2] for f in codec.encode_command(cmd, 0, 0.0)]
    assert np.allclose([v["stiffness"] for v in dec], k, atol=1e-9, rtol=0)
    assert np.allclose([v["damping"] for v in dec], xi, atol=1e-12, rtol=0)
    e_cmd = quant["command.tau_add"] + k * quant["command.q_ref"]
    e_st = _status_torque_error(client, direct.log, quant)
    n_ticks = direct.log.q_msr.shape[0]
    edges = np.linspace(0, n_ticks, WINDOWS + 1).astype(int)
    kernel_l1 = np.zeros(can_session.n)
    for j in range(can_session.n):
        for k0, k1 in zip(edges[:-1], edges[1:]):
            dd = _run_with(can_session, BiasedTransport(j, k0, k1, BIAS)).metrics["cosim_distance_m"] - d0
            kernel_l1[j] += abs(dd) / BIAS
    # linearity check of the probe on the most sensitive joint, whole run
    j = int(np.argmax(kernel_l1))
    up = _run_with(can_session, BiasedTransport(j, 0, n_ticks, BIAS)).metrics["cosim_distance_m"] - d0
    down = _run_with(can_session, BiasedTransport(j, 0, n_ticks, -BIAS)).metrics["cosim_distance_m"] - d0
    assert abs(up + down) <= 0.05 * max(abs(up), abs(down)) + 1e-12, (up, down)
    bound = 2.0 * float(np.sum((e_cmd + e_st) * kernel_l1))
    return dict(bound=bound, e_cmd=e_cmd, e_st=e_st, kernel_l1=kernel_l1)


def test_virtual_bus_gives_the_direct_landing_distance_within_the_quantisation_bound(direct_and_virtual, quantisation_bound):
    direct, virtual, _ = direct_and_virtual
    d_direct, d_virtual = direct.metrics["cosim_distance_m"], virtual.metrics["cosim_distance_m"]
    bound = quantisation_bound["bound"]
    print(f"\nlanding distance direct {d_direct:.9f} m, virtual bus {d_virtual:.9f} m, "
          f"difference {abs(d_virtual - d_direct):.3e} m, bound {bound:.3e} m; "
          f"e_cmd {quantisation_bound['e_cmd']}, e_st {quantisation_bound['e_st']}, "
          f"int|g| {quantisation_bound['kernel_l1']} m/(N.m)")
    assert d_virtual != d_direct  # the frames really went through the DBC rounding
    assert abs(d_virtual - d_direct) <= bound
    assert bound < 1e-4 * d_direct  # the bus costs far less than the 1 % the co-simulation is judged by
    s = virtual.metrics["transport_stats"]
    assert s["frames_lost"] == s["frames_late"] == s["frames_rejected"] == s["signals_clipped"] == 0
    assert s["frames_received"] == 2 * direct.log.q_msr.shape[0] * 3


def test_injected_bus_faults_land_in_metrics_json_and_the_run_completes(can_session, tmp_path):
    faults = dict(drop_rate=0.01, delay_rate=0.01, delay_ticks=2, corrupt_rate=0.01, seed=7)
    result = _run_with(can_session, CanTransport(can_session.n, faults=faults, log_path=tmp_path / "can.blf"))
    write_run(result, tmp_path / "run")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    s = m["transport_stats"]
    assert s["frames_lost"] == s["injected_dropped"] + s["injected_delayed"] > 0
    assert s["frames_late"] == s["injected_delayed"] - s["frames_pending"] > 0
    assert s["frames_rejected"] == s["injected_corrupted"] > 0
    assert np.isfinite(m["cosim_distance_m"])
    assert result.log.command_lost.sum() == s["command_held"] and result.log.status_lost.sum() == s["status_held"]


def test_master_cli_runs_over_the_virtual_bus(fmu_paths, tmp_path):
    from cosim.cli import main

    out = tmp_path / "run"
    code = main(["--config", str(CONFIG), "--plan", str(synthetic_plan_dir()), "--fmu", str(fmu_paths["cs"]),
                 "--out", str(out), "--transport", "virtual", "--quiet"])
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["transport"] == "virtual" and m["transport_stats"]["frames_received"] > 0


def test_master_cli_logs_bus_traffic_and_refuses_a_log_without_a_bus(fmu_paths, tmp_path, capsys):
    import can

    from cosim.cli import main

    args = ["--config", str(CONFIG), "--plan", str(synthetic_plan_dir()), "--fmu", str(fmu_paths["cs"]), "--quiet"]
    log = tmp_path / "traffic.asc"
    assert main(args + ["--out", str(tmp_path / "run"), "--transport", "virtual", "--can-log", str(log)]) == 0
    frames = list(can.LogReader(str(log)))
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert len(frames) >= m["transport_stats"]["frames_received"] > 0
    # every frame of the log is counted, the two Stopped heartbeats of close() included (they were 2 short)
    assert m["transport_stats"]["frames_logged"] == len(frames)
    # direct calls have nothing to log: a clear refusal, exit 2, no results written
    assert main(args + ["--out", str(tmp_path / "run2"), "--can-log", str(tmp_path / "x.blf")]) == 2
    assert not (tmp_path / "run2").exists() and not (tmp_path / "x.blf").exists()
    # the log replayed: the same controller matches it; a changed one differs, and a replay says so by its exit
    # code (it exited 0 with 627 differing frames, said nowhere but in metrics.json)
    assert main(args + ["--out", str(tmp_path / "replay"), "--transport", f"replay:{log}"]) == 0
    m = json.loads((tmp_path / "replay" / "metrics.json").read_text())["transport_stats"]
    assert m["frames_compared"] > 0 and m["frames_mismatched"] == 0 and m["first_mismatches"] == []
    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.read_text().replace("stiffness = [2000.0, 2000.0, 0.0]", "stiffness = [1990.0, 2000.0, 0.0]", 1))
    assert "1990.0" in changed.read_text()
    assert main(["--config", str(changed)] + args[2:] + ["--out", str(tmp_path / "replay2"),
                                                         "--transport", f"replay:{log}"]) == 4
    m = json.loads((tmp_path / "replay2" / "metrics.json").read_text())["transport_stats"]
    assert m["frames_mismatched"] > 0 and len(m["first_mismatches"]) == min(20, m["frames_mismatched"])
    assert "replay of the log" in (tmp_path / "replay2" / "report.md").read_text()
    # a replay that checks less than its log is no pass (both had exited 0): a log without its command frames,
    # and the log of a longer run, of which the frames after this run's end were never compared
    command_ids = set(JointFrameCodec(3).command_ids)
    bare = tmp_path / "no_commands.asc"
    with can.ASCWriter(str(bare)) as writer:
        for frame in frames:
            if frame.arbitration_id not in command_ids:
                writer.on_message_received(frame)
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "replay3"), "--transport", f"replay:{bare}"]) == 4
    assert "the replay did not check the whole log: no command frame of the log was compared" in capsys.readouterr().err
    longer = tmp_path / "longer.toml"
    longer.write_text(CONFIG.read_text().replace('extra_time = "braking"', "extra_time = 1.0", 1))
    long_log = tmp_path / "longer.asc"
    assert main(["--config", str(longer)] + args[2:] + ["--out", str(tmp_path / "long"), "--transport", "virtual",
                                                        "--can-log", str(long_log)]) == 0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "replay4"), "--transport", f"replay:{long_log}"]) == 4
    err = capsys.readouterr().err
    assert "command frames of the log come after the run's last tick" in err, err
    unchecked = json.loads((tmp_path / "replay4" / "metrics.json").read_text())["transport_stats"]
    assert unchecked["frames_mismatched"] == 0 and unchecked["frames_after_the_run"] > 0


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_replayed_master_log_reproduces_the_controller_commands(can_session, tmp_path, suffix):
    path = tmp_path / f"can{suffix}"
    faults = dict(drop_rate=0.01, corrupt_rate=0.01, delay_rate=0.01, delay_ticks=1, seed=3)
    recorded = _run_with(can_session, CanTransport(can_session.n, log_path=path, faults=faults))
    from cosim.can_bus import make_transport

    replay = make_transport(f"replay:{path}", can_session.n)
    _run_with(can_session, replay)
    s = replay.stats()
    assert s["frames_mismatched"] == 0, replay.mismatches
    assert s["frames_matched"] > 0.95 * 3 * recorded.log.q_msr.shape[0]
    assert s["status_held"] == recorded.metrics["transport_stats"]["status_held"]


def test_an_interrupt_after_the_run_puts_the_earlier_bus_log_back(fmu_paths, tmp_path, monkeypatch):
    # the transport writes its log when the loop ends, the run folder after metrics and figures: a Ctrl-C between
    # them left the new log beside the earlier results it did not belong to (user test)
    import cosim.run
    from cosim.cli import main

    args = ["--config", str(CONFIG), "--plan", str(synthetic_plan_dir()), "--fmu", str(fmu_paths["cs"]), "--quiet",
            "--out", str(tmp_path / "run"), "--transport", "virtual", "--can-log", str(tmp_path / "can.blf")]
    assert main(args) == 0
    earlier = (tmp_path / "can.blf").read_bytes()

    def interrupted(result, out):
        raise KeyboardInterrupt

    monkeypatch.setattr(cosim.run, "write_run", interrupted)     # the CLI imports it when it runs
    assert main(args + ["--scenario", "realistic"]) == 130
    assert (tmp_path / "can.blf").read_bytes() == earlier
    assert sorted(p.name for p in tmp_path.iterdir()) == ["can.blf", "run"]
    # without an earlier log the new one is removed: the CLI says nothing was written, and it had stayed
    fresh = [a if a != str(tmp_path / "can.blf") else str(tmp_path / "new.blf") for a in args]
    assert main(fresh + ["--scenario", "realistic"]) == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["can.blf", "run"]


def test_a_log_replays_under_the_scenario_and_bus_table_it_was_recorded_with(fmu_paths, tmp_path, capsys):
    """A replay was refused under the recording's own settings: a scenario's bus_faults ("settings ['faults'] do
    not apply to a replay") and a [bus] table's log and timing. The faults are in the log; the scenario's loss
    rates act after the bus (cosim/packet_loss.py) and are drawn again with its seed, so the same scenario replays
    the log without a difference."""
    from cosim.cli import main

    recorded = tmp_path / "faulted.toml"
    recorded.write_text(CONFIG.read_text() + '\n[scenarios.faulted]\ndescription = "bus faults and lost status"\n'
                        "seed = 5\nstatus_loss_rate = 0.02\ncommand_loss_rate = 0.01\n"
                        "bus_faults = { drop_rate = 0.01, delay_rate = 0.01, delay_ticks = 1, corrupt_rate = 0.01, "
                        "seed = 2 }\n\n[bus]\nkind = \"virtual\"\nheartbeat_period = 20\n")
    args = ["--config", str(recorded), "--plan", str(synthetic_plan_dir()), "--fmu", str(fmu_paths["cs"]), "--quiet",
            "--scenario", "faulted"]
    log = tmp_path / "faulted.blf"
    assert main(args + ["--out", str(tmp_path / "run"), "--can-log", str(log)]) == 0
    faults = json.loads((tmp_path / "run" / "metrics.json").read_text())["transport_stats"]
    assert faults["injected_dropped"] > 0 and faults["frames_rejected"] > 0 and faults["scenario_status_dropped"] > 0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "replay"), "--transport", f"replay:{log}"]) == 0, capsys.readouterr().err
    m = json.loads((tmp_path / "replay" / "metrics.json").read_text())["transport_stats"]
    assert m["frames_compared"] > 0 and m["frames_mismatched"] == 0 and m["unchecked"] is None
