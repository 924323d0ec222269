"""CAN transports: the controller/plant exchange as DBC frames on a python-can bus.

`CanTransport` implements the Transport interface of cosim/transport.py
(exchange_status, exchange_command, stats, close) with two python-can bus
nodes on the same channel:

    plant node  (Bus #1): sends JointStatus_Jj + Heartbeat_Plant, receives JointCommand_Jj
    controller  (Bus #2): sends JointCommand_Jj + Heartbeat_Controller, receives JointStatus_Jj

Frames are defined in cosim/bus.dbc and coded by cosim/can_codec.py (cantools).

Clock. Both nodes run in step with the co-simulation tick (1 ms): the sequence
counter of every frame is the tick at which it was produced, mod 256, and the
heartbeats carry the full tick. A receiver accepts a frame only if its CRC is
good and its counter is the current tick's; within one tick's receive window:
  - no frame of joint j arrived (dropped, or delayed)      -> frames_lost
  - a frame with a stale counter (1..127 ticks behind)     -> frames_late, dropped
  - a bad CRC / undecodable payload                        -> frames_rejected (crc_error)
  - a counter ahead, or a second frame of a joint          -> frames_rejected (out_of_sequence)
A message (status or command) is delivered only when every joint's frame was
accepted; otherwise exchange_* returns None and the receiver holds its last
message, as FRI does (status_held / command_held count these ticks). The
delivered message's seq is the tick it was sent at.

Receive window: on the in-process `virtual` bus a sent frame is queued at the
receiver at once, so the window ends when the queue is empty. On any other
interface (socketcan, real hardware) the receiver waits until all joints'
frames arrived or `rx_timeout_s` (default 2 ms) passed.

Faults (cosim/can_faults.py) are injected at each sender's transmit queue,
seeded; heartbeats are not faulted (they are the liveness reference).
All traffic on the bus can be logged (cosim/can_log.py, BLF/ASC by suffix) with
co-simulation time stamps; cosim/can_replay.py replays a log into the controller.

Entry point: make_transport(spec, n_joints, ...) -> Transport.
"""
from __future__ import annotations

import itertools
import time
import uuid
from pathlib import Path

import can

from .can_codec import FrameError, JointFrameCodec
from .can_faults import FaultConfigError, FaultInjector
from .can_log import BusLogWriter
from .transport import DirectTransport, JointCommand, JointStatus

NODE_BOOT, NODE_OPERATIONAL, NODE_STOPPED = 0, 1, 2
DEFAULT_HEARTBEAT_PERIOD = 10  # ticks (100 Hz at 1 kHz)
DEFAULT_RX_TIMEOUT_S = 0.002
MAX_LATE_TICKS = 127  # counter distance that still reads as "late" (the rest of the 8-bit circle is "ahead")


class TransportConfigError(ValueError):
    """A transport selection or setting that cannot be used (names the field)."""


class FrameReceiver:
    """Receiving side of one message kind (status at the controller, command at the plant).

    Per tick: begin(tick), feed(frame) for every frame that arrived, end() -> message or None.
    Parameters: codec, kind ('status' | 'command'), peer ('Plant' | 'Controller', whose heartbeat it checks).
    """

    def __init__(self, codec: JointFrameCodec, kind: str, peer: str):
        self.codec, self.kind, self.peer = codec, kind, peer
        self.n = codec.n_joints
        if kind == "status":
            self.ids, self._decode, self._build = codec.status_ids, codec.decode_status_frame, codec.status_from_values
        else:
            self.ids, self._decode, self._build = codec.command_ids, codec.decode_command_frame, codec.command_from_values
        self.heartbeat_id = codec.heartbeat_msgs[peer].frame_id
        self.c = dict(frames_received=0, frames_lost=0, frames_late=0, frames_rejected=0, frames_crc_error=0,
                      frames_out_of_sequence=0, frames_foreign=0, messages_held=0,
                      heartbeats_received=0, heartbeats_missed=0, heartbeats_rejected=0)
        self._last_hb_counter: int | None = None
        self.peer_tick: int | None = None  # tick of the peer's last heartbeat
        self.peer_state: int | None = None

    def begin(self, tick: int) -> None:
        self.tick = tick
        self._counter = tick & 0xFF
        self._values: list[dict | None] = [None] * self.n
        self._seen = [False] * self.n

    def complete(self) -> bool:
        return all(self._seen)

    def feed(self, frame: can.Message) -> None:
        fid = frame.arbitration_id
        if fid == self.heartbeat_id:
            self._heartbeat(frame)
            return
        j = self.ids.get(fid)
        if j is None:
            self.c["frames_foreign"] += 1  # another node's traffic (or our peer's other message kind)
            return
        try:
            _, counter, values = self._decode(frame)
        except FrameError:
            self._seen[j] = True  # it arrived, but it is unusable
            self.c["frames_rejected"] += 1
            self.c["frames_crc_error"] += 1
            return
        behind = (self._counter - counter) & 0xFF
        if 1 <= behind <= MAX_LATE_TICKS:
            self.c["frames_late"] += 1
        elif behind != 0 or self._values[j] is not None:
            self._seen[j] = True
            self.c["frames_rejected"] += 1
            self.c["frames_out_of_sequence"] += 1
        else:
            self._seen[j] = True
            self._values[j] = values
            self.c["frames_received"] += 1

    def end(self):
        self.c["frames_lost"] += sum(1 for s in self._seen if not s)
        if any(v is None for v in self._values):
            self.c["messages_held"] += 1
            return None
        return self._build(self.tick, self._values)

    def _heartbeat(self, frame: can.Message) -> None:
        try:
            _, counter, tick, state = self.codec.decode_heartbeat(frame)
        except FrameError:
            self.c["heartbeats_rejected"] += 1
            return
        if self._last_hb_counter is not None:
            self.c["heartbeats_missed"] += ((counter - self._last_hb_counter) & 0xFF) - 1
        self._last_hb_counter = counter
        self.peer_tick, self.peer_state = tick, state
        self.c["heartbeats_received"] += 1


class _Node:
    """One bus node: a python-can Bus, its heartbeat and its transmit-side fault injector."""

    def __init__(self, name: str, bus: can.BusABC, faults: FaultInjector, codec: JointFrameCodec, on_bus):
        self.name, self.bus, self.faults, self.codec, self._on_bus = name, bus, faults, codec, on_bus
        self._hb_counter = itertools.count()
        self.frames_sent = 0
        self.heartbeats_sent = 0

    def heartbeat(self, tick: int, t: float, state: int) -> None:
        self._put(self.codec.encode_heartbeat(self.name, next(self._hb_counter), tick, state, t))
        self.heartbeats_sent += 1

    def send(self, tick: int, t: float, frames: list[can.Message]) -> None:
        for frame in self.faults.apply(tick, frames):
            frame.timestamp = t  # the tick at which it reaches the bus (late frames: the later tick)
            self._put(frame)
            self.frames_sent += 1

    def _put(self, frame: can.Message) -> None:
        self.bus.send(frame)
        self._on_bus(frame)


class CanTransport:
    """Controller/plant exchange over a python-can bus (see the module docstring).

    Parameters:
        n_joints          number of joints (1..7; frames J1..Jn of the DBC)
        interface, channel python-can interface and channel ('virtual' with a fresh private channel by default)
        log_path          optional .blf/.asc file receiving all bus traffic (co-simulation time stamps)
        faults            optional fault table: {drop_rate, delay_rate, delay_ticks, corrupt_rate, seed} applied to
                          both directions, or {"status": {...}, "command": {...}} per direction
        heartbeat_period  ticks between heartbeats of each node (default 10)
        rx_timeout_s      receive window on non-virtual interfaces (default 2 ms)
        bus_kwargs        extra keyword arguments for can.Bus (bitrate, data_bitrate, ...)
        dbc_path          bus DBC (default cosim/bus.dbc)
        t0                co-simulation time of the boot heartbeats (the log's time origin)
    """

    def __init__(self, n_joints: int, interface: str = "virtual", channel: str | None = None, *,
                 log_path: str | Path | None = None, faults: dict | None = None,
                 heartbeat_period: int = DEFAULT_HEARTBEAT_PERIOD, rx_timeout_s: float | None = None,
                 bus_kwargs: dict | None = None, dbc_path: str | Path | None = None, t0: float = 0.0):
        if not isinstance(heartbeat_period, int) or heartbeat_period < 1:
            raise TransportConfigError(f"transport.heartbeat_period = {heartbeat_period!r}: must be a positive integer (ticks)")
        self.codec = JointFrameCodec(n_joints, dbc_path)
        self.n_joints = self.codec.n_joints
        self.interface = interface
        self.channel = channel if channel is not None else (f"cosim-{uuid.uuid4().hex[:8]}" if interface == "virtual" else None)
        if self.channel is None:
            # an example of the interface's own kind of channel (udp_multicast's is an IP multicast group)
            example = CHANNEL_EXAMPLES.get(interface, "vcan0")
            raise TransportConfigError(f"transport '{interface}': a channel is required (e.g. '{interface}:{example}')")
        self.virtual = interface == "virtual"
        self.rx_timeout_s = 0.0 if self.virtual else float(DEFAULT_RX_TIMEOUT_S if rx_timeout_s is None else rx_timeout_s)
        self.heartbeat_period = heartbeat_period
        status_faults, command_faults = split_faults(faults)
        self._log = BusLogWriter(log_path) if log_path is not None else None
        buses = []
        try:
            for _ in range(2):
                buses.append(_open_bus(interface, self.channel, bus_kwargs))
        except Exception:
            for b in buses:
                b.shutdown()
            if self._log is not None:
                self._log.abort()
            raise
        on_bus = self._log.log if self._log is not None else (lambda frame: None)
        self.plant = _Node("Plant", buses[0], status_faults, self.codec, on_bus)
        self.controller = _Node("Controller", buses[1], command_faults, self.codec, on_bus)
        self.status_rx = FrameReceiver(self.codec, "status", peer="Plant")     # at the controller node
        self.command_rx = FrameReceiver(self.codec, "command", peer="Controller")  # at the plant node
        self._first_tick: int | None = None
        self._last = (0, t0)
        self._closed = False
        self.plant.heartbeat(0, t0, NODE_BOOT)
        self.controller.heartbeat(0, t0, NODE_BOOT)
        self._drain(self.controller.bus, self.status_rx, begin_tick=None)  # boot heartbeats, nothing else
        self._drain(self.plant.bus, self.command_rx, begin_tick=None)

    @property
    def description(self) -> str:
        return f"{self.interface}:{self.channel}"

    # -- Transport interface ---------------------------------------------------
    def exchange_status(self, tick: int, t: float, status: JointStatus) -> JointStatus | None:
        """Plant node sends the joint status of this tick; the controller node receives it (or None)."""
        self._clock(tick, t)
        if (tick - self._first_tick) % self.heartbeat_period == 0:
            self.plant.heartbeat(tick, t, NODE_OPERATIONAL)
        self.plant.send(tick, t, self.codec.encode_status(status, tick, t))
        return self._drain(self.controller.bus, self.status_rx, begin_tick=tick)

    def exchange_command(self, tick: int, t: float, command: JointCommand) -> JointCommand | None:
        """Controller node sends the joint command of this tick; the plant node receives it (or None)."""
        self._clock(tick, t)
        if (tick - self._first_tick) % self.heartbeat_period == 0:
            self.controller.heartbeat(tick, t, NODE_OPERATIONAL)
        self.controller.send(tick, t, self.codec.encode_command(command, tick, t))
        return self._drain(self.plant.bus, self.command_rx, begin_tick=tick)

    def stats(self) -> dict:
        out = {}
        for key in self.status_rx.c:
            out[key] = self.status_rx.c[key] + self.command_rx.c[key]
        out.pop("messages_held")
        out["status_held"] = self.status_rx.c["messages_held"]
        out["command_held"] = self.command_rx.c["messages_held"]
        out["frames_sent"] = self.plant.frames_sent + self.controller.frames_sent
        out["heartbeats_sent"] = self.plant.heartbeats_sent + self.controller.heartbeats_sent
        for node in (self.plant, self.controller):
            for key, v in node.faults.counters().items():
                out[key] = out.get(key, 0) + v
        out["frames_pending"] = self.plant.faults.pending() + self.controller.faults.pending()
        out["signals_clipped"] = self.codec.signals_clipped
        out["frames_logged"] = self._log.frames_logged if self._log is not None else 0
        return out

    def close(self) -> None:
        """Stopped heartbeats, bus shutdown, and the log renamed onto its final name."""
        if self._closed:
            return
        self._closed = True
        tick, t = self._last
        try:
            self.plant.heartbeat(tick, t, NODE_STOPPED)
            self.controller.heartbeat(tick, t, NODE_STOPPED)
        finally:
            self.plant.bus.shutdown()
            self.controller.bus.shutdown()
            if self._log is not None:
                self.log_path = self._log.close()

    def abort(self) -> None:
        """Shut down after a failed run: the temporary log is deleted, an earlier log survives."""
        if self._closed:
            return
        self._closed = True
        self.plant.bus.shutdown()
        self.controller.bus.shutdown()
        if self._log is not None:
            self._log.abort()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close() if exc_type is None else self.abort()

    # -- internals ---------------------------------------------------------------
    def _clock(self, tick: int, t: float) -> None:
        if self._first_tick is None:
            self._first_tick = tick
        self._last = (tick, t)

    def _drain(self, bus: can.BusABC, rx: FrameReceiver, begin_tick: int | None):
        """Receive window of one tick at one node: feed every arriving frame to `rx`."""
        if begin_tick is None:  # start-up: only heartbeats are expected
            while (frame := bus.recv(0.0)) is not None:
                if frame.arbitration_id == rx.heartbeat_id:
                    rx.feed(frame)
            return None
        rx.begin(begin_tick)
        if self.virtual:
            while (frame := bus.recv(0.0)) is not None:
                rx.feed(frame)
        else:
            deadline = time.perf_counter() + self.rx_timeout_s
            while True:
                frame = bus.recv(max(0.0, deadline - time.perf_counter()))
                if frame is None:
                    break
                rx.feed(frame)
                if rx.complete():
                    while (frame := bus.recv(0.0)) is not None:  # whatever else is already queued
                        rx.feed(frame)
                    break
        return rx.end()


def _open_bus(interface: str, channel: str, bus_kwargs: dict | None) -> can.BusABC:
    kwargs = dict(bus_kwargs or {})
    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", True)  # the co-simulation time stamps travel with the frames
        kwargs.setdefault("protocol", can.CanProtocol.CAN_FD)
    else:
        kwargs.setdefault("fd", True)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        hint = ""
        if interface == "socketcan":
            hint = (f" (create it with `ip link add dev {channel} type vcan && ip link set {channel} mtu 72 up`"
                    f" for a virtual CAN FD bus; needs the vcan kernel module)")
        raise TransportConfigError(f"cannot open python-can bus interface '{interface}' channel '{channel}': {exc}{hint}") from exc


def split_faults(faults: dict | None, where: str = "transport.faults") -> tuple[FaultInjector, FaultInjector]:
    """One config for both directions, or per direction {'status': {...}, 'command': {...}}; `where` names the
    table in a message (the config's [scenarios.<name>] bus_faults, checked when the config is read)."""
    faults = dict(faults or {})
    try:
        if set(faults) & {"status", "command"}:
            unknown = set(faults) - {"status", "command"}
            if unknown:
                raise FaultConfigError(f"{where}: mix of per-direction tables and settings {sorted(unknown)}")
            return (FaultInjector.from_config(faults.get("status"), f"{where}.status", 0),
                    FaultInjector.from_config(faults.get("command"), f"{where}.command", 1))
        return (FaultInjector.from_config(faults, where, 0), FaultInjector.from_config(faults, where, 1))
    except FaultConfigError as exc:
        raise TransportConfigError(str(exc)) from None


# python-can's own defaults or usual names (udp_multicast: UdpMulticastBus.DEFAULT_GROUP_IPv4)
CHANNEL_EXAMPLES = {"udp_multicast": "239.74.163.2", "pcan": "PCAN_USBBUS1", "kvaser": "0", "ixxat": "0",
                    "vector": "0", "slcan": "/dev/ttyACM0", "serial": "/dev/ttyUSB0"}
SPEC_KEYS = {"kind", "interface", "channel", "log", "faults", "heartbeat_period", "rx_timeout_s", "bus_kwargs", "replay", "dbc"}


def parse_spec(spec: str | dict | None) -> dict:
    """'none' | 'virtual[:channel]' | '<interface>:<channel>' | 'replay:<log>' | a config table -> normalised dict."""
    if spec is None:
        return {"kind": "none"}
    if isinstance(spec, str):
        head, _, tail = spec.strip().partition(":")
        head = head.lower()
        if head in ("none", "direct", ""):
            if tail:
                raise TransportConfigError(f"transport '{spec}': 'none' takes no channel")
            return {"kind": "none"}
        if head == "replay":
            if not tail:
                raise TransportConfigError(f"transport '{spec}': give the log to replay, e.g. 'replay:logs/nominal.blf'")
            return {"kind": "replay", "replay": tail}
        return {"kind": head, "channel": tail or None}
    if isinstance(spec, dict):
        unknown = set(spec) - SPEC_KEYS
        if unknown:
            raise TransportConfigError(f"transport table: unknown key(s) {sorted(unknown)}; known: {sorted(SPEC_KEYS)}")
        out = dict(spec)
        kind = out.pop("kind", None) or out.pop("interface", None) or ("replay" if "replay" in out else "none")
        out.pop("interface", None)
        if not isinstance(kind, str):
            raise TransportConfigError(f"transport.kind = {kind!r}: must be a string")
        if ":" in kind:
            # the string form's meaning (default.toml documents kind = "virtual:<name>", "<interface>:<channel>",
            # "replay:<log>"): they were refused as no python-can interface
            parsed = parse_spec(kind)
            for key in ("channel", "replay"):
                if parsed.get(key) is not None and out.get(key) not in (None, parsed[key]):
                    raise TransportConfigError(f"transport table: kind = '{kind}' and {key} = {out[key]!r} disagree")
            out.update({k: v for k, v in parsed.items() if v is not None})
            return out
        out["kind"] = kind.lower() if kind.lower() in ("none", "direct", "virtual", "replay") else kind
        if out["kind"] == "direct":
            out["kind"] = "none"
        return out
    raise TransportConfigError(f"transport = {spec!r}: expected a string like 'virtual' or a table")


def make_transport(spec: str | dict | None, n_joints: int, *, log_path: str | Path | None = None,
                   faults: dict | None = None, t0: float = 0.0, **overrides):
    """Build the controller/plant transport selected by a config value or a command-line string.

    spec: 'none' (DirectTransport, the default), 'virtual' (python-can virtual bus, private channel),
          'virtual:<name>', '<interface>:<channel>' (e.g. 'socketcan:vcan0'), 'replay:<log.blf|log.asc>',
          or a table {kind|interface, channel, log, faults, heartbeat_period, rx_timeout_s, bus_kwargs, dbc, replay}.
    Keyword arguments (log_path, faults, heartbeat_period, ...) override the table's values when not None.
    A log path, faults or other bus settings with 'none' are refused (nothing would be logged or faulted).
    """
    cfg = parse_spec(spec)
    if log_path is not None:
        cfg["log"] = log_path
    if faults is not None:
        cfg["faults"] = faults
    for key, v in overrides.items():
        if key not in SPEC_KEYS:
            raise TypeError(f"make_transport() got an unexpected keyword argument '{key}'")
        if v is not None:
            cfg[key] = v
    kind = cfg.pop("kind")
    if kind == "none":
        extra = {k for k, v in cfg.items() if v}
        if extra:
            raise TransportConfigError(f"transport 'none' (direct calls) has no bus: settings {sorted(extra)} do not apply; "
                                       "choose 'virtual' or an interface to use them")
        return DirectTransport()
    if kind == "replay":
        from .can_replay import ReplayTransport
        unsupported = {k for k, v in cfg.items() if v and k not in ("replay", "dbc")}
        if unsupported:
            raise TransportConfigError(f"transport 'replay': settings {sorted(unsupported)} do not apply to a replay")
        return ReplayTransport(cfg["replay"], n_joints, dbc_path=cfg.get("dbc"))
    if kind not in can.interfaces.VALID_INTERFACES:
        raise TransportConfigError(f"transport '{kind}': not a python-can interface; use 'none', 'virtual', 'replay:<log>' "
                                   f"or one of {sorted(can.interfaces.VALID_INTERFACES)}")
    if cfg.get("replay"):
        raise TransportConfigError(f"transport '{kind}': 'replay' only applies to kind 'replay'")
    return CanTransport(n_joints, kind, cfg.get("channel"), log_path=cfg.get("log"), faults=cfg.get("faults"),
                        heartbeat_period=(DEFAULT_HEARTBEAT_PERIOD if cfg.get("heartbeat_period") is None
                                          else cfg["heartbeat_period"]),      # 0 is refused, not the default
                        rx_timeout_s=cfg.get("rx_timeout_s"), bus_kwargs=cfg.get("bus_kwargs"),
                        dbc_path=cfg.get("dbc"), t0=t0)
