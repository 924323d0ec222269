"""CAN transports (cosim/can_*.py): DBC codec, fault counting, BLF/ASC logs, replay, vcan0.

All tests but the vcan0 one run on python-can's in-process virtual bus. The
closed loop here is a toy plant (three damped inertias under the FRI impedance
law) so that these tests do not need the FMUs; the co-simulation master's own
run over the bus is tested in tests/test_can_cosim.py.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import can
import numpy as np
import pytest
from cantools.autosar import compute_profile2_crc

from cosim.can_bus import CanTransport, TransportConfigError, make_transport
from cosim.can_codec import JointFrameCodec, e2e_crc
from cosim.can_log import LogPathError, read_log
from cosim.can_replay import ReplayError, ReplayTransport, replay_controller
from cosim.transport import DirectTransport, JointCommand, JointStatus

N = 3
DT = 1e-3


class ToyController:
    """A deterministic FRI client: sine references, stiffness 2000/2000/0, tau_add from the held status."""

    def __init__(self):
        self.held: JointStatus | None = None

    def __call__(self, tick: int, t: float, status: JointStatus | None) -> JointCommand:
        if status is not None:
            self.held = status
        q = self.held.q_msr if self.held is not None else np.zeros(N)
        dq = self.held.dq_msr if self.held is not None else np.zeros(N)
        phase = 2 * np.pi * tick / 500
        return JointCommand(seq=tick, q_ref=np.array([0.5, -0.4, 1.2]) * np.sin(phase),
                            stiffness=np.array([2000.0, 2000.0, 0.0]), damping=np.full(N, 0.7),
                            tau_add=np.array([0.0, 0.0, 3.0 * np.cos(phase)]) - 2.0 * q - 0.3 * dq)


def toy_loop(transport, ticks=1500):
    """Toy plant + controller through `transport`; returns the commands the controller produced."""
    ctrl = ToyController()
    q, dq, applied, commands = np.zeros(N), np.zeros(N), None, []
    for k in range(ticks):
        t = k * DT
        status = transport.exchange_status(k, t, JointStatus(k, q.copy(), dq.copy(), 5.0 * np.sin(q)))
        cmd = ctrl(k, t, status)
        commands.append(cmd)
        got = transport.exchange_command(k, t, cmd)
        applied = got if got is not None else applied
        if applied is not None:
            tau = applied.stiffness * (applied.q_ref - q) - 40.0 * applied.damping * dq + applied.tau_add
            dq = dq + DT * tau / 1.5
            q = q + DT * dq
    return commands


# -- codec -----------------------------------------------------------------------
def test_round_trip_within_quantisation():
    codec = JointFrameCodec(N)
    quant = codec.quantisation()
    rng = np.random.default_rng(0)
    for k in range(300):
        st = JointStatus(k, rng.uniform(-4.19, 4.19, N), rng.uniform(-8.38, 8.38, N), rng.uniform(-209, 209, N))
        cmd = JointCommand(k, rng.uniform(-4.19, 4.19, N), rng.uniform(0, 5000, N), rng.uniform(0, 1, N), rng.uniform(-209, 209, N))
        dec = [codec.decode_status_frame(f) for f in codec.encode_status(st, k, 0.0)]
        assert [d[0] for d in dec] == list(range(N)) and all(d[1] == k & 0xFF for d in dec)
        got = codec.status_from_values(k, [d[2] for d in dec])
        for field in ("q_msr", "dq_msr", "tau_msr"):
            err = np.abs(getattr(got, field) - getattr(st, field))
            assert np.all(err <= quant[f"status.{field}"] * (1 + 1e-9)), field
        decc = [codec.decode_command_frame(f) for f in codec.encode_command(cmd, k, 0.0)]
        gotc = codec.command_from_values(k, [d[2] for d in decc])
        for field in ("q_ref", "stiffness", "damping", "tau_add"):
            err = np.abs(getattr(gotc, field) - getattr(cmd, field))
            assert np.all(err <= quant[f"command.{field}"] * (1 + 1e-9)), field
    assert codec.signals_clipped == 0


def test_quantisation_and_ranges_hold_lwr4plus_limits():
    codec = JointFrameCodec(N)
    q = codec.quantisation()
    assert q["status.q_msr"] == pytest.approx(2.5e-7) and q["command.tau_add"] == pytest.approx(1.25e-5)
    pos = codec.status_msgs[0].get_signal_by_name("Position")
    vel = codec.status_msgs[0].get_signal_by_name("Velocity")
    tau = codec.command_msgs[0].get_signal_by_name("Torque")
    k = codec.command_msgs[0].get_signal_by_name("Stiffness")
    assert pos.maximum >= np.radians(210) and pos.minimum <= -np.radians(170)   # paper q1 range and KUKA +-170 deg
    assert vel.maximum >= 2 * np.radians(204)                                  # compliant link up to 2 x motor speed
    assert tau.maximum >= 176 and tau.minimum <= -176
    assert k.minimum == 0 and k.maximum == 5000
    # the controller's settings are exact on the bus
    cmd = JointCommand(0, np.zeros(N), np.array([2000.0, 2000.0, 0.0]), np.full(N, 0.7), np.zeros(N))
    vals = [codec.decode_command_frame(f)[2] for f in codec.encode_command(cmd, 0, 0.0)]
    assert [v["stiffness"] for v in vals] == [2000.0, 2000.0, 0.0]
    assert all(abs(v["damping"] - 0.7) < 1e-12 for v in vals)


def test_values_beyond_the_range_are_clipped_and_counted():
    codec = JointFrameCodec(N)
    st = JointStatus(0, np.array([5.0, 0.0, 0.0]), np.array([0.0, -9.0, 0.0]), np.zeros(N))
    dec = [codec.decode_status_frame(f)[2] for f in codec.encode_status(st, 0, 0.0)]
    assert dec[0]["q_msr"] == pytest.approx(4.1943035) and dec[1]["dq_msr"] == pytest.approx(-8.388608)
    assert codec.signals_clipped == 2


def test_crc_is_the_autosar_profile2_crc_and_catches_every_single_bit_flip():
    codec = JointFrameCodec(N)
    st = JointStatus(7, np.array([0.1, 0.2, 0.3]), np.ones(N), np.ones(N))
    frame = codec.encode_status(st, 7, 0.0)[1]
    assert frame.data[0] == compute_profile2_crc(bytes(frame.data), frame.arbitration_id & 0xFF)
    rng = np.random.default_rng(1)
    for _ in range(100):
        payload = rng.integers(0, 256, 12, dtype=np.uint8).tobytes()
        assert e2e_crc(payload, 0x12) == compute_profile2_crc(payload, 0x12)
    from cosim.can_codec import FrameError
    for bit in range(8 * len(frame.data)):
        data = bytearray(frame.data)
        data[bit // 8] ^= 1 << (bit % 8)
        bad = can.Message(arbitration_id=frame.arbitration_id, data=data, is_fd=True, is_extended_id=False)
        with pytest.raises(FrameError):
            codec.decode_status_frame(bad)


# -- transport on the virtual bus ------------------------------------------------
def test_nominal_virtual_bus_delivers_every_message_quantised():
    with make_transport("virtual", N) as tr:
        cmds_bus = toy_loop(tr, 600)
        s = tr.stats()
    assert s["frames_lost"] == s["frames_late"] == s["frames_rejected"] == 0
    assert s["status_held"] == s["command_held"] == 0
    assert s["frames_received"] == s["frames_sent"] == 2 * N * 600
    assert s["heartbeats_missed"] == 0 and s["heartbeats_received"] == 2 + 2 * 60
    assert s["signals_clipped"] == 0
    cmds_direct = toy_loop(DirectTransport(), 600)
    # the toy loop is stable, so the bus's rounding only nudges the commands
    diff = max(np.max(np.abs(a.q_ref - b.q_ref)) for a, b in zip(cmds_bus, cmds_direct))
    assert diff < 1e-9  # references do not depend on the status
    dtau = max(np.max(np.abs(a.tau_add - b.tau_add)) for a, b in zip(cmds_bus, cmds_direct))
    assert 0 < dtau < 1e-3


@pytest.mark.parametrize("faults", [
    dict(drop_rate=0.02, seed=3),
    dict(delay_rate=0.02, delay_ticks=3, seed=4),
    dict(corrupt_rate=0.02, seed=5),
    dict(drop_rate=0.01, delay_rate=0.01, delay_ticks=2, corrupt_rate=0.01, seed=6),
])
def test_injected_faults_are_counted(faults):
    with make_transport("virtual", N, faults=faults) as tr:
        toy_loop(tr, 1000)
        s = tr.stats()
    # receiver's view equals the injector's ground truth
    assert s["frames_lost"] == s["injected_dropped"] + s["injected_delayed"]
    assert s["frames_late"] == s["injected_delayed"] - s["frames_pending"]
    assert s["frames_rejected"] == s["frames_crc_error"] == s["injected_corrupted"]
    assert s["frames_out_of_sequence"] == 0
    total = s["injected_dropped"] + s["injected_delayed"] + s["injected_corrupted"]
    assert total > 0
    assert 0 < s["status_held"] + s["command_held"] <= total
    assert s["frames_received"] == 2 * N * 1000 - total
    json.dumps(s)  # lands in metrics.json as is


def test_faults_are_reproducible_by_seed():
    def run(seed):
        with make_transport("virtual", N, faults=dict(drop_rate=0.05, corrupt_rate=0.05, seed=seed)) as tr:
            cmds = toy_loop(tr, 400)
            return tr.stats(), np.array([c.tau_add for c in cmds])
    (s1, c1), (s2, c2), (s3, _) = run(11), run(11), run(12)
    assert s1 == s2 and np.array_equal(c1, c2)
    assert s1 != s3


def test_out_of_sequence_and_foreign_frames_are_rejected():
    tr = CanTransport(N)
    codec = tr.codec
    intruder = can.Bus(interface="virtual", channel=tr.channel, preserve_timestamps=True)
    try:
        st = JointStatus(0, np.zeros(N), np.zeros(N), np.zeros(N))
        assert tr.exchange_status(0, 0.0, st) is not None
        # a frame from the future (counter ahead) and a duplicate arrive with tick 1's frames
        intruder.send(codec.encode_status(st, 9, 0.001)[0])
        intruder.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
        got = tr.exchange_status(1, 0.001, st)
        intruder.send(codec.encode_status(st, 2, 0.002)[1])  # duplicate of tick 2's joint-2 frame, sent first
        got2 = tr.exchange_status(2, 0.002, st)
        s = tr.stats()
    finally:
        intruder.shutdown()
        tr.close()
    assert got is not None and got.seq == 1     # the stray frame is dropped, the message still complete
    assert got2 is not None                      # the first of two identical frames is accepted
    assert s["frames_out_of_sequence"] == 2 and s["frames_foreign"] == 1      # the 0x321 frame


def test_lost_status_means_the_controller_holds():
    with make_transport("virtual", N, faults={"status": dict(drop_rate=1.0, seed=0)}) as tr:
        st = JointStatus(0, np.ones(N), np.ones(N), np.ones(N))
        assert tr.exchange_status(0, 0.0, st) is None
        cmd = JointCommand(0, np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N))
        assert tr.exchange_command(0, 0.0, cmd) is not None
        assert tr.stats()["status_held"] == 1 and tr.stats()["command_held"] == 0


# -- logs -------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_logged_frames_are_read_back_intact(tmp_path, suffix):
    path = tmp_path / f"can{suffix}"
    sent: list[can.Message] = []
    tr = CanTransport(N, log_path=path, faults=dict(drop_rate=0.01, delay_rate=0.01, corrupt_rate=0.01, seed=2))
    original = tr.plant._on_bus

    def tap(frame):
        sent.append(can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id, data=bytes(frame.data),
                                is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, is_extended_id=False))
        original(frame)
    tr.plant._on_bus = tr.controller._on_bus = tap
    toy_loop(tr, 500)
    assert not path.exists()  # written under a temporary name until the run closes
    tr.close()
    back = read_log(path)  # can.LogReader -> BLFReader / ASCReader
    reader = can.BLFReader if suffix == ".blf" else can.ASCReader
    assert len(list(reader(str(path)))) == len(back)
    assert len(back) == len(sent) + 2  # the two boot heartbeats went on the bus before the tap was set
    assert [m.arbitration_id for m in back[:2]] == [0x701, 0x702]
    for a, b in zip(sent, back[2:]):
        assert a.equals(b, timestamp_delta=1e-6, check_channel=False, check_direction=False), (a, b)
    ticks = np.array([m.timestamp for m in back])
    assert ticks[0] == 0.0 and np.all(np.diff(ticks) >= 0) and ticks[-1] == pytest.approx(0.499)
    assert tr.stats()["frames_logged"] == len(back)


def test_log_suffix_is_checked_and_a_failed_run_keeps_the_earlier_log(tmp_path):
    with pytest.raises(LogPathError, match="suffix"):
        make_transport("virtual", N, log_path=tmp_path / "can.txt")
    path = tmp_path / "can.blf"
    with make_transport("virtual", N, log_path=path) as tr:
        toy_loop(tr, 50)
    first = path.read_bytes()
    with pytest.raises(RuntimeError):
        with make_transport("virtual", N, log_path=path) as tr:
            toy_loop(tr, 30)
            raise RuntimeError("diverged")
    assert path.read_bytes() == first and list(tmp_path.iterdir()) == [path]


# -- replay --------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".blf", ".asc"])
@pytest.mark.parametrize("faults", [None, dict(drop_rate=0.02, delay_rate=0.02, delay_ticks=2, corrupt_rate=0.02, seed=9)])
def test_replayed_log_reproduces_the_controller_commands(tmp_path, suffix, faults):
    path = tmp_path / f"can{suffix}"
    with make_transport("virtual", N, log_path=path, faults=faults) as tr:
        toy_loop(tr, 800)
        rec = tr.stats()
    rep = replay_controller(path, ToyController(), N)
    s = rep.stats()
    assert s["frames_mismatched"] == 0, rep.mismatches
    assert s["frames_matched"] > 0
    # every command frame on the bus was compared (corrupted ones cannot be)
    command_ids = JointFrameCodec(N).command_ids
    command_frames_on_bus = sum(1 for m in read_log(path) if m.arbitration_id in command_ids)
    assert s["frames_matched"] + s["frames_uncomparable"] == command_frames_on_bus
    # the controller saw what it saw in the recording
    assert s["status_held"] == rec["status_held"]


def _restamped(path, out, stamp, first=None):
    """The log at `path` written to `out` with each frame's time stamp t replaced by stamp(i, t), after the frame
    `first` if given."""
    writer = can.ASCWriter(str(out)) if out.suffix == ".asc" else can.BLFWriter(str(out))
    if first is not None:
        writer.on_message_received(first)
    for i, m in enumerate(read_log(path)):
        m.timestamp = stamp(i, m.timestamp)
        writer.on_message_received(m)
    writer.stop()
    return out


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_log_of_another_time_origin_with_jitter_replays_by_its_heartbeats_clock(tmp_path, suffix):
    """A hardware logger stamps frames with its own clock (epoch time, jitter): such a log found no frame at the
    run's ticks and exited 4. The plant heartbeats carry their tick, so the log's clock is recovered from them."""
    path = tmp_path / f"can{suffix}"
    with make_transport("virtual", N, log_path=path, faults=dict(drop_rate=0.02, delay_rate=0.02, seed=4)) as tr:
        toy_loop(tr, 600)
    own = replay_controller(path, ToyController(), N).stats()
    assert own["log_clock"]["origin_s"] == pytest.approx(0.0, abs=1e-9)
    assert own["log_clock"]["period_s"] == pytest.approx(DT, rel=1e-9)
    # epoch time, a clock 20 ppm fast, each tick's frames stamped up to 0.15 ms late and 25 us apart on the bus
    epoch, rng, seen = 1.7654e9, np.random.default_rng(5), {}

    def stamp(_i, t):
        k = round(t / DT)
        if k not in seen:
            seen[k] = [rng.uniform(0.0, 0.15e-3), 0]
        late, n = seen[k]
        seen[k][1] += 1
        return epoch + t * (1 + 2e-5) + late + 25e-6 * n

    # the logger started 3.2 s before the run and saw another node's frame then (ASC stamps from its first frame)
    other = can.Message(timestamp=epoch - 3.2, arbitration_id=0x321, data=bytes(8), is_extended_id=False)
    moved = _restamped(path, tmp_path / f"hw{suffix}", stamp, first=other)
    rep = replay_controller(moved, ToyController(), N)
    s = rep.stats()
    assert s["frames_mismatched"] == 0 and s["ticks_without_log"] == 0 and s["unchecked"] is None, rep.mismatches
    for key in ("frames_matched", "frames_uncomparable", "status_held", "frames_late", "frames_lost"):
        assert s[key] == own[key], key
    assert s["log_clock"]["origin_s"] == pytest.approx(epoch if suffix == ".blf" else 3.2, abs=2e-4)
    assert s["log_clock"]["period_s"] == pytest.approx(DT * (1 + 2e-5), rel=1e-4)
    # as a transport of the master, whose ticks are at k x DT
    live = make_transport(f"replay:{moved}", N)
    toy_loop(live, 600)
    assert live.stats()["frames_mismatched"] == 0 and live.stats()["frames_matched"] == own["frames_matched"]
    # heartbeats that are not on one clock (one of them a tick ahead of its time stamp) are refused, naming it
    codec = JointFrameCodec(N)
    hb = codec.heartbeat_msgs["Plant"].frame_id
    frames = read_log(path)
    off = [i for i, m in enumerate(frames) if m.arbitration_id == hb][30]
    _, counter, tick, state = codec.decode_heartbeat(frames[off])
    frames[off] = codec.encode_heartbeat("Plant", counter, tick + 1, state, frames[off].timestamp)
    bad = tmp_path / f"bad{suffix}"
    writer = can.ASCWriter(str(bad)) if suffix == ".asc" else can.BLFWriter(str(bad))
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    with pytest.raises(ReplayError, match=rf"not on one tick clock: the one of tick {tick + 1} at .* 0\.9\d periods off"):
        ReplayTransport(bad, N)
    # a run at another rate than the log's is not a check of it
    slow = make_transport(f"replay:{path}", N)
    for k in range(100):
        slow.exchange_status(k, 2 * k * DT, None)
        slow.exchange_command(k, 2 * k * DT, JointCommand(k, np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N)))
    assert "the log ticks every 1 ms (its plant heartbeats), the run every 2 ms" in slow.stats()["unchecked"]


def test_replay_detects_a_changed_controller(tmp_path):
    path = tmp_path / "can.blf"
    with make_transport("virtual", N, log_path=path) as tr:
        toy_loop(tr, 300)

    class Changed(ToyController):
        def __call__(self, tick, t, status):
            cmd = super().__call__(tick, t, status)
            if tick == 150:
                cmd.tau_add = cmd.tau_add + np.array([0.0, 1e-4, 0.0])  # 4 LSB on one joint at one tick
            return cmd
    rep = replay_controller(path, Changed(), N)
    assert rep.stats()["frames_mismatched"] == 1 and rep.mismatches[0][:2] == (150, "JointCommand_J2")


def test_replay_as_a_transport_spec(tmp_path):
    path = tmp_path / "can.asc"
    with make_transport("virtual", N, log_path=path) as tr:
        toy_loop(tr, 100)
    rep = make_transport(f"replay:{path}", N)
    assert isinstance(rep, ReplayTransport)
    toy_loop(rep, 100)
    assert rep.stats()["frames_matched"] == N * 100 and rep.stats()["frames_mismatched"] == 0


# -- selection ---------------------------------------------------------------------------
def test_make_transport_selection_and_errors(tmp_path):
    assert isinstance(make_transport("none", N), DirectTransport)
    assert isinstance(make_transport(None, N), DirectTransport)
    tr = make_transport({"kind": "virtual", "channel": "sel-test", "heartbeat_period": 5}, N)
    assert isinstance(tr, CanTransport) and tr.description == "virtual:sel-test" and tr.heartbeat_period == 5
    tr.close()
    with pytest.raises(TransportConfigError, match="not a python-can interface"):
        make_transport("nosuchbus:can0", N)
    with pytest.raises(TransportConfigError, match="do not apply"):
        make_transport("none", N, log_path=tmp_path / "x.blf")
    with pytest.raises(TransportConfigError, match="unknown key"):
        make_transport({"kind": "virtual", "bitrate": 1}, N)
    with pytest.raises(TransportConfigError, match="drop_rate"):
        make_transport("virtual", N, faults={"drop_rate": 1.5})
    with pytest.raises(TransportConfigError, match="unknown bus-fault"):
        make_transport("virtual", N, faults={"loss": 0.1})
    with pytest.raises(ValueError, match="joints 1..7"):
        make_transport("virtual", 8)
    # a table's kind in the string form default.toml documents (it was refused as no python-can interface)
    from cosim.can_bus import parse_spec

    tr = make_transport({"kind": "virtual:table-test", "heartbeat_period": 5}, N)
    assert tr.description == "virtual:table-test"
    tr.close()
    assert parse_spec({"kind": "socketcan:vcan0"}) == {"kind": "socketcan", "channel": "vcan0"}
    assert parse_spec({"kind": "replay:logs/a.blf"}) == {"kind": "replay", "replay": "logs/a.blf"}
    with pytest.raises(TransportConfigError, match="disagree"):
        parse_spec({"kind": "virtual:a", "channel": "b"})
    # taken as a 100 % drop rate, and as the default period (user test)
    with pytest.raises(TransportConfigError, match="drop_rate' = True: must be a probability"):
        make_transport("virtual", N, faults={"drop_rate": True})
    with pytest.raises(TransportConfigError, match="heartbeat_period = 0"):
        make_transport({"kind": "virtual", "heartbeat_period": 0}, N)
    from cosim.can_log import LogPathError

    (tmp_path / "d.blf").mkdir()        # found only at the rename after the whole run, the log left hidden
    with pytest.raises(LogPathError, match="is a folder"):
        make_transport("virtual", N, log_path=tmp_path / "d.blf")


# -- vcan0 ----------------------------------------------------------------------------------
def _vcan0_available() -> str | None:
    """None if vcan0 can be used, else the reason it cannot."""
    try:
        import socket
        socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"no SocketCAN in this kernel/container ({exc})"
    if subprocess.run(["ip", "link", "show", "vcan0"], capture_output=True).returncode != 0:
        if shutil.which("ip") is None:
            return "vcan0 does not exist and the `ip` tool is missing"
        made = subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True, text=True)
        if made.returncode != 0:
            return f"vcan0 does not exist and cannot be created: {made.stderr.strip()} (needs root and the vcan kernel module)"
    subprocess.run(["ip", "link", "set", "vcan0", "mtu", "72"], capture_output=True)  # CAN FD frames
    subprocess.run(["ip", "link", "set", "vcan0", "up"], capture_output=True)
    return None


def test_vcan0_socketcan_loop():
    reason = _vcan0_available()
    if reason is not None:
        pytest.skip(f"vcan0 test skipped: {reason}")
    with make_transport("socketcan:vcan0", N, faults=dict(drop_rate=0.01, seed=1)) as tr:
        toy_loop(tr, 300)
        s = tr.stats()
    assert s["frames_lost"] == s["injected_dropped"] and s["frames_rejected"] == 0
    assert s["frames_received"] == 2 * N * 300 - s["injected_dropped"]


def test_a_missing_channel_is_asked_for_with_an_example_of_the_interfaces_own_kind():
    # udp_multicast was given 'udp_multicast:vcan0' as its example, no multicast group
    from can.interfaces.udp_multicast import UdpMulticastBus

    from cosim.can_bus import TransportConfigError, make_transport

    with pytest.raises(TransportConfigError, match=f"e.g. 'udp_multicast:{UdpMulticastBus.DEFAULT_GROUP_IPv4}'"):
        make_transport("udp_multicast", 3)
    with pytest.raises(TransportConfigError, match="e.g. 'socketcan:vcan0'"):
        make_transport("socketcan", 3)


@pytest.mark.parametrize("junk", [b"not a log at all", b"LOGG" + bytes(40), bytes(range(256)) * 3])
def test_a_file_that_is_no_bus_log_is_refused_naming_it(tmp_path, junk):
    """python-can's readers raise struct.error ("unpack requires a buffer of 72 bytes") and the like on a damaged
    or foreign file: the replay says what the file is not."""
    path = tmp_path / "junk.blf"
    path.write_bytes(junk)
    with pytest.raises(ReplayError, match=rf"bus log '{re.escape(str(path))}' cannot be read as a BLF log"):
        ReplayTransport(path, N)
