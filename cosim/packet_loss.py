"""Lost FRI packets on any transport: a wrapper that drops messages at given rates.

A lost message is reported as `None`, so the receiver holds the last message it
got, as FRI does (a late or lost command: the robot keeps the previous one).
The loss pattern is drawn up front from a seeded PCG64 stream (stream 2 of the
scenario seed), so a scenario is reproducible whatever the transport.

Inputs/outputs: the `Transport` interface of cosim/transport.py, wrapping `inner`.
Parameters: command_loss_rate, status_loss_rate (probabilities per tick), seed, n_ticks.
stats() adds scenario_commands_dropped, scenario_status_dropped (the messages this wrapper dropped) to the
inner transport's counters; metrics.json's top-level commands_lost / status_lost count every tick without a
message, whatever lost it (this wrapper or bus faults).
"""
from __future__ import annotations

import numpy as np


class LossyTransport:
    def __init__(self, inner, n_ticks: int, command_loss_rate: float = 0.0, status_loss_rate: float = 0.0,
                 seed: int = 0):
        rng = np.random.default_rng([seed, 2])
        self.inner = inner
        self.command_lost = rng.random(n_ticks) < command_loss_rate
        self.status_lost = rng.random(n_ticks) < status_loss_rate
        self.commands_lost = 0
        self.status_lost_count = 0

    def exchange_status(self, tick, t, status):
        got = self.inner.exchange_status(tick, t, status)
        if tick < len(self.status_lost) and self.status_lost[tick]:
            self.status_lost_count += 1
            return None
        return got

    def exchange_command(self, tick, t, command):
        got = self.inner.exchange_command(tick, t, command)
        if tick < len(self.command_lost) and self.command_lost[tick]:
            self.commands_lost += 1
            return None
        return got

    def stats(self) -> dict:
        s = dict(self.inner.stats())
        s.update(scenario_commands_dropped=self.commands_lost, scenario_status_dropped=self.status_lost_count)
        return s

    def close(self) -> None:
        self.inner.close()

    def abort(self) -> None:
        getattr(self.inner, "abort", self.inner.close)()
