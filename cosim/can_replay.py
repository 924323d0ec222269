"""Replay of a recorded bus log into the controller: a regression test of the controller's commands.

`ReplayTransport` implements the Transport interface. In place of the live
plant status it hands the controller the status frames recorded in a BLF/ASC
log (read with python-can's readers) at the same co-simulation time, through
the same receiver logic as the live run (cosim/can_bus.FrameReceiver): the
controller sees the messages, holds and rejections of the bus that it saw when
the log was recorded. A scenario's loss rates act after the bus
(cosim/packet_loss.py), so they are not in the log: replay under the scenario the
log was recorded with, whose seed draws them again (its bus_faults are in the log
and are not injected again; the master drops them, and a [bus] table's recording
settings, for a replay). The log's frames are put on the run's ticks by the plant's
heartbeats, which carry their tick (DBC `Tick`): a least-squares line through their
(tick, time stamp) gives the log's time origin and tick period, so a log of another
time origin (a hardware logger's epoch time) or with jitter of its time stamps
(up to a third of a period) replays as one from --can-log does, whose stamps are the
run's, from 0. A log with fewer than two valid plant heartbeats is read by time
stamp alone (the run's times). The commands the controller now computes are encoded with the
same DBC codec and compared byte for byte with the recorded command frames:

- a recorded frame with the current tick's counter is compared with this tick's
  replayed frame; a late recorded frame (stale counter) with the replayed frame
  of the tick it was produced in;
- a recorded frame that fails its CRC (a corrupted frame) cannot be compared and
  is counted as `frames_uncomparable`; frames the recording lost are absent.

stats(): frames_compared, frames_matched, frames_mismatched, frames_uncomparable,
ticks_without_log, frames_after_the_run (the log's command frames later than the
last tick replayed: the log is of a longer run, and those were not checked),
log_clock (the heartbeats' time origin and tick period, or None), plus
the controller-side receiver counters; `mismatches` lists (tick, frame name,
recorded hex, replayed hex) of the first 20 mismatches. `unchecked()` says what a
replay that found no difference did not check (nothing compared, frames after the run).
exchange_command returns the live command, so the master's plant keeps running.

`replay_controller(log, step, n_joints)` drives a controller function without a
master, over the ticks of the log: step(tick, t, status | None) -> JointCommand.
"""
from __future__ import annotations

import bisect
from pathlib import Path
from typing import Callable

import can

from .can_codec import FrameError, JointFrameCodec
from .can_log import LogPathError, read_log
from .transport import JointCommand, JointStatus

TIME_TOLERANCE_S = 1e-5  # frames of one tick share its time stamp; ASC keeps microseconds
# a frame is put on the tick nearest its time stamp by the heartbeats' clock; a heartbeat farther than this (in
# periods) from that clock's line means the log is not of one tick clock
HEARTBEAT_SCATTER_MAX = 1.0 / 3.0
# the run's period against the log's: more apart than this (relative) and the log is of another rate
PERIOD_MISMATCH_REL = 1e-3


class ReplayError(ValueError):
    """A log that cannot be replayed (names the file)."""


class ReplayTransport:
    """Transport that feeds recorded status frames to the controller and checks its commands."""

    def __init__(self, log_path: str | Path, n_joints: int, dbc_path: str | Path | None = None):
        from .can_bus import FrameReceiver  # here to keep the import graph one-way (can_bus imports this lazily)

        self.log_path = Path(log_path)
        self.codec = JointFrameCodec(n_joints, dbc_path)
        try:
            self.frames = read_log(self.log_path)
        except (FileNotFoundError, LogPathError):
            raise
        except Exception as exc:  # noqa: BLE001 - python-can's readers raise struct.error, ValueError, zlib.error...
            raise ReplayError(f"bus log '{self.log_path}' cannot be read as a {self.log_path.suffix[1:].upper()} log "
                              f"(python-can: {type(exc).__name__}: {exc}): not such a log, or a damaged one") from None
        if not self.frames:
            raise ReplayError(f"bus log '{self.log_path}' holds no frames")
        self._times = [f.timestamp for f in self.frames]
        if any(b < a for a, b in zip(self._times, self._times[1:])):
            raise ReplayError(f"bus log '{self.log_path}': time stamps are not in order")
        plant_ids = set(self.codec.status_ids) | {self.codec.heartbeat_msgs["Plant"].frame_id}
        self._plant_ids = plant_ids
        self._command_ids = set(self.codec.command_ids)
        self.status_rx = FrameReceiver(self.codec, "status", peer="Plant")
        self._replayed: dict[tuple[int, int], bytes] = {}  # (frame id, counter) -> replayed payload
        self.c = dict(frames_compared=0, frames_matched=0, frames_mismatched=0, frames_uncomparable=0, ticks_without_log=0)
        self.mismatches: list[tuple[int, str, str, str]] = []
        self._last_t = None     # the time of the last tick whose commands were replayed
        self._last_tick = None
        self._run_period = None     # t / tick of the run's latest tick > 0 (against the log's period)
        self.clock = self._heartbeat_clock()    # (origin, period) of the log's ticks, or None: by time stamp
        if self.clock is not None:
            self._by_tick: dict[int, list[can.Message]] = {}
            for f in self.frames:
                self._by_tick.setdefault(self._tick_of(f.timestamp), []).append(f)

    def _heartbeat_clock(self) -> tuple[float, float] | None:
        """The log's tick clock from the plant's heartbeats (any node state, CRC intact): origin + tick x period,
        fitted by least squares; None with fewer than two ticks among them. ReplayError where the heartbeats are
        not on one clock (a heartbeat more than a third of a period off the line, a period <= 0)."""
        import numpy as np

        beats = [(tick, stamp) for tick, _, stamp in self._plant_heartbeats()]
        if len({k for k, _ in beats}) < 2:
            return None
        k, t = np.array(beats, dtype=float).T
        period, origin = np.polyfit(k, t, 1)
        if not period > 0:
            raise ReplayError(f"bus log '{self.log_path}': the plant heartbeats' ticks do not increase with their time "
                              f"stamps (period {period:g} s)")
        scatter = np.abs(t - (origin + period * k)) / period
        worst = int(np.argmax(scatter))
        if scatter[worst] > HEARTBEAT_SCATTER_MAX:
            raise ReplayError(f"bus log '{self.log_path}': the plant heartbeats are not on one tick clock: the one of "
                              f"tick {int(k[worst])} at {t[worst]:.6f} s is {scatter[worst]:.2f} periods off the line "
                              f"through them all (origin {origin:.6f} s, period {1e3 * period:.6f} ms)")
        return float(origin), float(period)

    def _plant_heartbeats(self) -> list[tuple[int, int, float]]:
        """(tick, node state, time stamp) of every plant heartbeat of the log whose CRC is intact."""
        hb_id, beats = self.codec.heartbeat_msgs["Plant"].frame_id, []
        for frame in self.frames:
            if frame.arbitration_id == hb_id:
                try:
                    _, _, tick, state = self.codec.decode_heartbeat(frame)
                except FrameError:
                    continue
                beats.append((tick, state, frame.timestamp))
        return beats

    def _tick_of(self, timestamp: float) -> int:
        origin, period = self.clock
        return int(round((timestamp - origin) / period))

    def _frames(self, tick: int, t: float) -> list[can.Message]:
        """The log's frames of the run's tick: by the heartbeats' clock, or by time stamp without one."""
        if self.clock is None:
            return self._at(t)
        if tick > 0:
            self._run_period = t / tick
        return self._by_tick.get(tick, [])

    def _at(self, t: float) -> list[can.Message]:
        lo = bisect.bisect_left(self._times, t - TIME_TOLERANCE_S)
        hi = bisect.bisect_right(self._times, t + TIME_TOLERANCE_S)
        return self.frames[lo:hi]

    def exchange_status(self, tick: int, t: float, status: JointStatus) -> JointStatus | None:
        frames = self._frames(tick, t)
        if not frames:
            self.c["ticks_without_log"] += 1
        self.status_rx.begin(tick)
        for frame in frames:
            if frame.arbitration_id in self._plant_ids:
                self.status_rx.feed(frame)
        return self.status_rx.end()

    def exchange_command(self, tick: int, t: float, command: JointCommand) -> JointCommand | None:
        self._last_t, self._last_tick = t, tick
        counter = tick & 0xFF
        for frame in self.codec.encode_command(command, tick, t):
            self._replayed[(frame.arbitration_id, counter)] = bytes(frame.data)
        for frame in self._frames(tick, t):
            if frame.arbitration_id not in self._command_ids:
                continue
            try:
                _, rec_counter, _ = self.codec.decode_command_frame(frame)
            except FrameError:
                self.c["frames_uncomparable"] += 1
                continue
            replayed = self._replayed.get((frame.arbitration_id, rec_counter))
            self.c["frames_compared"] += 1
            if replayed is not None and replayed == bytes(frame.data):
                self.c["frames_matched"] += 1
            else:
                self.c["frames_mismatched"] += 1
                if len(self.mismatches) < 20:
                    name = self.codec._by_id[frame.arbitration_id].name
                    self.mismatches.append((tick, name, bytes(frame.data).hex(), replayed.hex() if replayed else "-"))
        return command

    def frames_after_the_run(self) -> int:
        """The log's command frames later than the last tick replayed (all of them before any tick)."""
        commands = [f for f in self.frames if f.arbitration_id in self._command_ids]
        if self.clock is not None:
            last = float("-inf") if self._last_tick is None else self._last_tick
            return sum(1 for f in commands if self._tick_of(f.timestamp) > last)
        after = float("-inf") if self._last_t is None else self._last_t + TIME_TOLERANCE_S
        return sum(1 for f in commands if f.timestamp > after)

    def unchecked(self, after: int | None = None) -> str | None:
        """Why a replay without a mismatch checked less than its log: no command frame compared (a log without
        them, or with every one corrupted), or command frames after the run's end (`after`, counted here if not
        given). None if it checked them all."""
        reasons = []
        if self.c["frames_compared"] == 0:
            reasons.append(f"no command frame of the log was compared ({self.c['frames_uncomparable']} failed their "
                           "CRC)")
        after = self.frames_after_the_run() if after is None else after
        if after:
            reasons.append(f"{after} command frames of the log come after the run's last tick (a log of a longer "
                           "run?)")
        if self.clock is not None and self._run_period is not None \
                and abs(self._run_period / self.clock[1] - 1) > PERIOD_MISMATCH_REL:
            reasons.append(f"the log ticks every {1e3 * self.clock[1]:.6g} ms (its plant heartbeats), the run every "
                           f"{1e3 * self._run_period:.6g} ms: its frames were compared by tick number")
        return "; ".join(reasons) or None

    def stats(self) -> dict:
        out = dict(self.c)
        out["frames_after_the_run"] = after = self.frames_after_the_run()
        out["unchecked"] = self.unchecked(after)
        out["log_clock"] = (None if self.clock is None else
                            {"origin_s": self.clock[0], "period_s": self.clock[1]})
        for key, v in self.status_rx.c.items():
            out[key] = v
        out["status_held"] = out.pop("messages_held")
        out["signals_clipped"] = self.codec.signals_clipped
        # the first differing frames (tick, frame, logged and replayed payload): they were kept nowhere
        out["first_mismatches"] = [list(m) for m in self.mismatches]
        return out

    def close(self) -> None:
        pass

    # -- the log's clock -----------------------------------------------------
    def ticks(self) -> list[tuple[int, float]]:
        """(tick, t) of every tick the log covers: from the plant's first operational heartbeat to its last frame,
        t on the run's clock (tick x the heartbeats' period, from 0, whatever the log's time origin)."""
        if self.clock is None:
            raise ReplayError(f"bus log '{self.log_path}': fewer than two plant heartbeats, the tick clock cannot be "
                              "recovered")
        operational = [tick for tick, state, _ in self._plant_heartbeats() if state == 1]
        if not operational:
            raise ReplayError(f"bus log '{self.log_path}': no operational plant heartbeat, the run's ticks are unknown")
        last = max(self._tick_of(f.timestamp) for f in self.frames if f.arbitration_id in self._plant_ids)
        period = self.clock[1]
        return [(k, k * period) for k in range(operational[0], last + 1)]


def replay_controller(log_path: str | Path, step: Callable[[int, float, JointStatus | None], JointCommand],
                      n_joints: int, dbc_path: str | Path | None = None) -> ReplayTransport:
    """Run `step` on the recorded status of every tick of a log; returns the transport (see its stats())."""
    replay = ReplayTransport(log_path, n_joints, dbc_path)
    for tick, t in replay.ticks():
        status = replay.exchange_status(tick, t, None)
        replay.exchange_command(tick, t, step(tick, t, status))
    return replay
