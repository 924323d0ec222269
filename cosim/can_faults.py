"""Seeded bus-fault injection between a node and the bus: lost, late and corrupted frames.

A `FaultInjector` sits at a sender's transmit queue. Each tick it takes the
frames the node wants to send and returns the frames that reach the bus now:

- drop:    a frame is lost (never reaches the bus), with probability `drop_rate`;
- delay:   a frame reaches the bus `delay_ticks` ticks late, with probability
           `delay_rate` (the receiver sees a stale sequence counter: a late frame);
- corrupt: one random data bit of a frame is flipped after its CRC was computed,
           with probability `corrupt_rate` (the receiver's CRC check rejects it).

The three draws are exclusive per frame (drop, else delay, else corrupt). The
random stream is numpy's PCG64 seeded with `seed`, so a scenario is reproducible.

Config (dict, e.g. a TOML table), all optional:
    drop_rate = 0.0, delay_rate = 0.0, delay_ticks = 1, corrupt_rate = 0.0, seed = 0
Outputs: `apply(tick, frames) -> frames due now`; counters injected_dropped,
injected_delayed, injected_corrupted.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np

FAULT_KEYS = {"drop_rate", "delay_rate", "delay_ticks", "corrupt_rate", "seed"}


class FaultConfigError(ValueError):
    """A fault-injection setting that cannot be used."""


@dataclass
class FaultInjector:
    drop_rate: float = 0.0
    delay_rate: float = 0.0
    delay_ticks: int = 1
    corrupt_rate: float = 0.0
    seed: int = 0
    injected_dropped: int = 0
    injected_delayed: int = 0
    injected_corrupted: int = 0
    _pending: deque = field(default_factory=deque, repr=False)  # (due tick, frame), due ticks nondecreasing

    def __post_init__(self):
        for name in ("drop_rate", "delay_rate", "corrupt_rate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:   # true is no rate
                raise FaultConfigError(f"bus fault '{name}' = {v!r}: must be a probability in [0, 1]")
        if self.drop_rate + self.delay_rate + self.corrupt_rate > 1.0:
            raise FaultConfigError("bus faults: drop_rate + delay_rate + corrupt_rate must not exceed 1 (one fault per frame)")
        if not isinstance(self.delay_ticks, int) or not 1 <= self.delay_ticks <= 127:
            raise FaultConfigError(f"bus fault 'delay_ticks' = {self.delay_ticks!r}: must be an integer in 1..127 "
                                   "(a frame later than 127 ticks cannot be told apart from an out-of-sequence one "
                                   "by the 8-bit sequence counter)")
        self._rng = np.random.default_rng(self.seed)
        self.active = (self.drop_rate + self.delay_rate + self.corrupt_rate) > 0.0

    @classmethod
    def from_config(cls, cfg: dict | None, where: str = "faults", seed_offset: int = 0) -> "FaultInjector":
        """Build from a config table; unknown keys are refused by name. `seed_offset` separates the
        random streams of the two directions (status, command) that share one configured seed."""
        cfg = dict(cfg or {})
        unknown = set(cfg) - FAULT_KEYS
        if unknown:
            raise FaultConfigError(f"{where}: unknown bus-fault setting(s) {sorted(unknown)}; known: {sorted(FAULT_KEYS)}")
        seed = cfg.pop("seed", 0)
        if not isinstance(seed, int) or seed < 0:
            raise FaultConfigError(f"{where}.seed = {seed!r}: must be a non-negative integer")
        try:
            return cls(seed=seed + seed_offset, **cfg)
        except FaultConfigError as exc:
            raise FaultConfigError(f"{where}: {exc}") from None

    def apply(self, tick: int, frames: list[can.Message]) -> list[can.Message]:
        """Frames that reach the bus at `tick`: earlier delayed frames now due, then this tick's survivors."""
        out = []
        while self._pending and self._pending[0][0] <= tick:
            out.append(self._pending.popleft()[1])
        if not self.active:
            return out + frames
        draws = self._rng.random(len(frames))
        for frame, u in zip(frames, draws):
            if u < self.drop_rate:
                self.injected_dropped += 1
            elif u < self.drop_rate + self.delay_rate:
                self.injected_delayed += 1
                self._pending.append((tick + self.delay_ticks, frame))
            elif u < self.drop_rate + self.delay_rate + self.corrupt_rate:
                self.injected_corrupted += 1
                out.append(self._corrupt(frame))
            else:
                out.append(frame)
        return out

    def _corrupt(self, frame: can.Message) -> can.Message:
        data = bytearray(frame.data)
        bit = int(self._rng.integers(0, 8 * len(data)))
        data[bit // 8] ^= 1 << (bit % 8)  # a single flipped bit: CRC-8 detects every one
        return can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                           data=data, is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch)

    def pending(self) -> int:
        """Delayed frames not yet on the bus (still in the transmit queue when a run ends)."""
        return len(self._pending)

    def counters(self) -> dict:
        return dict(injected_dropped=self.injected_dropped, injected_delayed=self.injected_delayed,
                    injected_corrupted=self.injected_corrupted)
