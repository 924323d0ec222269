"""One IPOPT solve of any of the planner's NLPs (stage 1, the swing, the segments, the held-pose check).

CasADi catches an interrupt (Ctrl-C, or SIGTERM under `atomicdir.sigterm_as_interrupt`) that arrives during
IPOPT's iterations and returns the solve as failed (NonIpopt_Exception_Thrown). The planner would then go on to
its next guess, and a `kill` during a long plan ended with a finished plan and exit 0. `solve_nlp` raises the
interrupt again after the solve.
Inputs: a CasADi nlpsol Function and its arguments. Output: its result dict, as `solver(**args)`.
"""
from __future__ import annotations

from atomicdir import raise_pending_interrupt


def solve_nlp(solver, **args) -> dict:
    """`solver(**args)`, then the interrupt that CasADi may have caught during the solve raised again."""
    sol = solver(**args)
    raise_pending_interrupt()
    return sol
