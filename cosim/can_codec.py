"""DBC codec: JointStatus / JointCommand <-> CAN frames, through cantools and cosim/bus.dbc.

The frames are defined once, in `cosim/bus.dbc`; this module only maps the
fields of the transport messages (cosim/transport.py) to the DBC signals and
adds end-to-end protection:

- byte 0 of every frame is a CRC-8 of AUTOSAR E2E profile 2's kind (CRC-8H2F, the
  CRC of `cantools.autosar.compute_profile2_crc` given one data ID) over bytes
  1..end and a data ID, the low byte of the frame ID, so a corrupted frame is
  detected. It is not profile 2 itself: that takes the data ID from a list of 16
  indexed by a 4-bit counter, where this counter has 8 bits and the data ID is
  fixed (0x101 and 0x701 share theirs); a profile-2 receiver would refuse these frames. The CRC is taken
  from a 256-entry table built once by `crccheck` (cantools' own CRC backend),
  because crccheck's bitwise loop costs ~15 us per frame, more than the cantools
  encoding itself; tests check it against `compute_profile2_crc`;
- byte 1 is a sequence counter (message sequence number mod 256), so late and
  out-of-sequence frames are detected by the receiver (cosim/can_bus.py).

Signals are encoded with `Message.encode(..., strict=False)` after clipping each
value to the signal's [minimum, maximum] from the DBC (a drive saturates, it does
not refuse); a NaN, for which no safe value exists, is sent as 0; every clipped or
NaN value is counted in `signals_clipped` (metrics.json transport_stats).

Inputs/outputs:
    encode_status(status, counter, t)   -> list[can.Message]   (n_joints frames)
    decode_status_frame(frame)          -> (joint, counter, dict of physical values)
    encode_command(command, counter, t) -> list[can.Message]
    decode_command_frame(frame)         -> (joint, counter, dict)
    encode_heartbeat(node, counter, tick, state, t) / decode_heartbeat(frame)
    quantisation() -> {signal: LSB/2} (the worst-case rounding error of each signal)
Parameters: n_joints (1..7, the DBC defines J1..J7), dbc_path.
"""
from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import crccheck

from .transport import JointCommand, JointStatus

DEFAULT_DBC = Path(__file__).with_name("bus.dbc")
MAX_JOINTS = 7

# transport field -> DBC signal name (JointStatus_Jj and JointCommand_Jj messages)
STATUS_SIGNALS = {"q_msr": "Position", "dq_msr": "Velocity", "tau_msr": "Torque"}
COMMAND_SIGNALS = {"q_ref": "RefPosition", "tau_add": "Torque", "stiffness": "Stiffness", "damping": "Damping"}
NODES = ("Plant", "Controller")


class FrameError(ValueError):
    """A frame that cannot be accepted: bad CRC, wrong length or undecodable payload."""


class DbcError(RuntimeError):
    """The DBC file does not define the frames this codec needs."""


def _data_id(frame_id: int) -> int:
    return frame_id & 0xFF


def _crc8h2f_table() -> list[int]:
    """CRC-8H2F (poly 0x2F) register update per byte: table[r ^ b] is the register after byte b."""
    class _Crc8H2FNoInit(crccheck.crc.Crc8Base):  # same polynomial as Crc8Autosar, init/xorout 0
        _poly, _initvalue, _xor_output, _reflect_input, _reflect_output = 0x2F, 0x00, 0x00, False, False
    return [int(_Crc8H2FNoInit.calc([b])) for b in range(256)]


_CRC_TABLE = _crc8h2f_table()
_CRC_INIT = crccheck.crc.Crc8Autosar._initvalue
_CRC_XOR_OUT = crccheck.crc.Crc8Autosar._xor_output


def e2e_crc(payload: bytes, data_id: int) -> int:
    """The profile-2 CRC of a payload (byte 0 excluded) with one data ID: equals cantools.autosar.compute_profile2_crc
    given that data ID as an integer."""
    reg = _CRC_INIT
    for b in payload[1:]:
        reg = _CRC_TABLE[reg ^ b]
    return _CRC_TABLE[reg ^ data_id] ^ _CRC_XOR_OUT


class JointFrameCodec:
    """Encoder/decoder of the co-simulation bus frames for `n_joints` joints."""

    def __init__(self, n_joints: int, dbc_path: str | Path | None = None):
        self.dbc_path = Path(dbc_path) if dbc_path is not None else DEFAULT_DBC
        if not 1 <= int(n_joints) <= MAX_JOINTS:
            raise ValueError(f"n_joints={n_joints}: the bus DBC {self.dbc_path} defines joints 1..{MAX_JOINTS}")
        self.n_joints = int(n_joints)
        try:
            self.db = cantools.database.load_file(str(self.dbc_path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise DbcError(f"cannot read the bus DBC {self.dbc_path}: {exc}") from exc
        self.status_msgs = [self._message(f"JointStatus_J{j}", STATUS_SIGNALS.values()) for j in range(1, self.n_joints + 1)]
        self.command_msgs = [self._message(f"JointCommand_J{j}", COMMAND_SIGNALS.values()) for j in range(1, self.n_joints + 1)]
        self.heartbeat_msgs = {node: self._message(f"Heartbeat_{node}", ("NodeState", "Tick")) for node in NODES}
        self.status_ids = {m.frame_id: j for j, m in enumerate(self.status_msgs)}
        self.command_ids = {m.frame_id: j for j, m in enumerate(self.command_msgs)}
        self.heartbeat_ids = {m.frame_id: node for node, m in self.heartbeat_msgs.items()}
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self.signals_clipped = 0
        self._limits: dict[tuple[int, str], tuple[float, float]] = {}

    def _message(self, name: str, signals) -> cantools.database.can.Message:
        try:
            msg = self.db.get_message_by_name(name)
        except KeyError:
            raise DbcError(f"{self.dbc_path}: message {name} is missing") from None
        _check_e2e_layout(msg, self.dbc_path)
        have = {s.name for s in msg.signals}
        missing = [s for s in signals if s not in have]
        if missing:
            raise DbcError(f"{self.dbc_path}: message {name} lacks signals {missing}")
        return msg

    # -- helpers -------------------------------------------------------------
    def _clip(self, msg, name: str, value: float) -> float:
        key = (msg.frame_id, name)
        limits = self._limits.get(key)
        if limits is None:
            sig = msg.get_signal_by_name(name)
            limits = self._limits[key] = (float(sig.minimum), float(sig.maximum))
        v = float(value)
        if v < limits[0]:
            self.signals_clipped += 1
            return limits[0]
        if v > limits[1]:
            self.signals_clipped += 1
            return limits[1]
        if v != v:  # NaN: no safe value exists; send 0 and count it
            self.signals_clipped += 1
            return 0.0
        return v

    def _frame(self, msg, values: dict, t: float) -> can.Message:
        # cantools encodes every signal (the CRC signal as 0); the CRC then fills its signal, byte 0
        # (the DBC layout is checked at construction: 8-bit CRC signal at bit 0)
        payload = bytearray(msg.encode(values, scaling=True, strict=False))
        payload[0] = e2e_crc(payload, _data_id(msg.frame_id))
        return can.Message(timestamp=t, arbitration_id=msg.frame_id, is_extended_id=False, data=payload,
                           is_fd=msg.is_fd, bitrate_switch=msg.is_fd)

    def _decode(self, frame: can.Message) -> tuple[object, dict]:
        msg = self._by_id.get(frame.arbitration_id)
        if msg is None:
            raise FrameError(f"frame ID 0x{frame.arbitration_id:03X} is not defined in {self.dbc_path.name}")
        if len(frame.data) != msg.length:
            raise FrameError(f"{msg.name}: {len(frame.data)} data bytes, the DBC says {msg.length}")
        if frame.data[0] != e2e_crc(frame.data, _data_id(msg.frame_id)):
            raise FrameError(f"{msg.name}: CRC mismatch")
        try:
            return msg, msg.decode(bytes(frame.data), decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises several types for undecodable payloads
            raise FrameError(f"{msg.name}: undecodable payload ({exc})") from exc

    # -- joint status --------------------------------------------------------
    def encode_status(self, status: JointStatus, counter: int, t: float) -> list[can.Message]:
        frames = []
        for j, msg in enumerate(self.status_msgs):
            values = {"StatusCRC": 0, "StatusCounter": counter & 0xFF}
            for field, sig in STATUS_SIGNALS.items():
                values[sig] = self._clip(msg, sig, getattr(status, field)[j])
            frames.append(self._frame(msg, values, t))
        return frames

    def decode_status_frame(self, frame: can.Message) -> tuple[int, int, dict]:
        msg, values = self._decode(frame)
        j = self.status_ids.get(msg.frame_id)
        if j is None:
            raise FrameError(f"{msg.name} is not a joint status frame of joints 1..{self.n_joints}")
        return j, int(values["StatusCounter"]), {f: float(values[s]) for f, s in STATUS_SIGNALS.items()}

    # -- joint command -------------------------------------------------------
    def encode_command(self, command: JointCommand, counter: int, t: float) -> list[can.Message]:
        frames = []
        for j, msg in enumerate(self.command_msgs):
            values = {"CommandCRC": 0, "CommandCounter": counter & 0xFF}
            for field, sig in COMMAND_SIGNALS.items():
                values[sig] = self._clip(msg, sig, getattr(command, field)[j])
            frames.append(self._frame(msg, values, t))
        return frames

    def decode_command_frame(self, frame: can.Message) -> tuple[int, int, dict]:
        msg, values = self._decode(frame)
        j = self.command_ids.get(msg.frame_id)
        if j is None:
            raise FrameError(f"{msg.name} is not a joint command frame of joints 1..{self.n_joints}")
        return j, int(values["CommandCounter"]), {f: float(values[s]) for f, s in COMMAND_SIGNALS.items()}

    # -- heartbeat -----------------------------------------------------------
    def encode_heartbeat(self, node: str, counter: int, tick: int, state: int, t: float) -> can.Message:
        msg = self.heartbeat_msgs[node]
        values = {"HeartbeatCRC": 0, "HeartbeatCounter": counter & 0xFF, "NodeState": int(state), "Tick": int(tick) & 0xFFFFFFFF}
        return self._frame(msg, values, t)

    def decode_heartbeat(self, frame: can.Message) -> tuple[str, int, int, int]:
        """-> (node, counter, tick, state)"""
        msg, values = self._decode(frame)
        node = self.heartbeat_ids.get(msg.frame_id)
        if node is None:
            raise FrameError(f"{msg.name} is not a heartbeat")
        return node, int(values["HeartbeatCounter"]), int(values["Tick"]), int(values["NodeState"])

    # -- messages from decoded frames ----------------------------------------
    def status_from_values(self, seq: int, per_joint: list[dict]) -> JointStatus:
        return JointStatus(seq=seq, **{f: np.array([v[f] for v in per_joint]) for f in STATUS_SIGNALS})

    def command_from_values(self, seq: int, per_joint: list[dict]) -> JointCommand:
        return JointCommand(seq=seq, **{f: np.array([v[f] for v in per_joint]) for f in COMMAND_SIGNALS})

    def quantisation(self) -> dict[str, float]:
        """Worst-case rounding error (half an LSB) of each transported field, from the DBC scalings."""
        out = {}
        for field, sig in STATUS_SIGNALS.items():
            out[f"status.{field}"] = 0.5 * float(self.status_msgs[0].get_signal_by_name(sig).scale)
        for field, sig in COMMAND_SIGNALS.items():
            out[f"command.{field}"] = 0.5 * float(self.command_msgs[0].get_signal_by_name(sig).scale)
        return out


def _check_e2e_layout(msg, dbc_path: Path) -> None:
    """The E2E profile-2 helpers put the CRC in byte 0; the counter must be byte 1."""
    by_start = {(s.start, s.length): s.name for s in msg.signals}
    if not by_start.get((0, 8), "").endswith("CRC") or not by_start.get((8, 8), "").endswith("Counter"):
        raise DbcError(f"{dbc_path}: message {msg.name} must carry an 8-bit *CRC signal in byte 0 "
                       f"and an 8-bit *Counter signal in byte 1")
