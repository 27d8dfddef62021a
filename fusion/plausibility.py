"""What fusion knows of a worker's report without seeing its measurement (paper §V).

The covariance P_i(k|k), the innovation variance S_i(k) and the LQ gain L_i(k) of hypothesis i
depend on no measurement: they are computed offline, once (``pac.core.bank``), and a worker's filter
follows them exactly — from the prior at tick 0, and after a hand-off too, since a hand-off
takes only the fused estimate and keeps the hypothesis's own covariance
(``pac.workers.hypothesis``). So a report of tick k is *plausible* only if

* its P equals P_i(k|k) (within rounding),
* its log-likelihood respects the Gaussian bound ℓ_i = −½(ln 2πS_i + ν²/S_i) ≤ −½ ln 2πS_i(k)
  (eq. 7), and
* its control is the separation control of its own estimate, u_i = −L_i(k)(x̂_i − x_ref(k)),
  with x_ref(k) = [ψ_cmd(k), 0, 0] from the plant's measurement of tick k.

Only the estimate x̂_i itself (and with it ν) cannot be checked without the measurement: a
forger with the right tick and a valid key can still lie within these rules (docs/deploy.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Final

import numpy as np

from pac import wire
from pac.core import bank
from pac.core.moving import Slot
from pac.core.scenario import Hypothesis, Scenario

#: Relative tolerance on P (rounding of the worker's own recursion, symmetrized on the wire).
P_RTOL: Final = 1e-9
#: Tolerance on u_i, relative to max(1, |u_i|).
U_RTOL: Final = 1e-9
#: Slack on the log-likelihood bound [nats] (rounding of ln S).
LOGLIK_ATOL: Final = 1e-9


class _Sequences:
    """One hypothesis's offline quantities as plain floats, per tick (a check is a handful of
    scalar operations: cheaper than numpy's per-call overhead on 3 × 3 arrays)."""

    def __init__(self, seq: bank.HypothesisSequences) -> None:
        self.P = [tuple(float(v) for v in row) for P in seq.P for row in P]  # 3 rows a tick
        self.scale = [float(np.max(np.abs(P))) for P in seq.P]
        self.bound = [-0.5 * math.log(2.0 * math.pi * float(S)) for S in seq.S]
        self.L = [tuple(float(v) for v in L) for L in seq.lq_gain]
        self.L_steady = tuple(float(v) for v in seq.lq_gain_steady)


class ReportCheck:
    """The plausibility rules of one scenario's bank."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        self.offline = {wid: _Sequences(seq) for wid, seq in
                        zip(sc.hypothesis_ids, bank.hypothesis_sequences(sc), strict=True)}

    def admit(self, slot: Slot) -> None:
        """A moving bank's newcomer: its offline sequences, θ's own from tick 0 (the same
        functions as the scenario's hypotheses: ``pac.core.bank``)."""
        one = dataclasses.replace(self.scenario,
                                  hypotheses=(Hypothesis(slot.id, slot.J, slot.C),))
        self.offline[slot.id] = _Sequences(bank.hypothesis_sequences(one)[0])

    def retire(self, wid: str) -> None:
        self.offline.pop(wid, None)

    def problem(self, rep: wire.WorkerReport, psi_cmd: float | None) -> str | None:
        """None if ``rep`` is plausible for its tick, else what is wrong with it. ``psi_cmd``
        is ψ_cmd(k) of the plant's measurement of the tick; without it (the measurement has
        not reached this replica) u cannot be checked."""
        seq = self.offline.get(rep.wid)
        if seq is None:
            return f"{rep.wid!r} is not a hypothesis of the bank"
        k = rep.k
        j = min(k, len(seq.bound) - 1)  # past the horizon the recursion has converged
        ref = seq.P[3 * j:3 * j + 3]
        err = max(abs(a - b) for row, row_ref in zip(rep.P, ref, strict=True)
                  for a, b in zip(row, row_ref, strict=True))
        if not err <= P_RTOL * seq.scale[j]:
            return f"P differs from P_i({k}|{k}) by {err:.3g}"
        if not rep.loglik <= seq.bound[j] + LOGLIK_ATOL:
            return f"loglik {rep.loglik:.6g} above the bound {seq.bound[j]:.6g} of S_i({k})"
        if psi_cmd is None:
            return None
        L = seq.L[k] if k < len(seq.L) else seq.L_steady
        x = rep.x
        u = -((x[0] - psi_cmd) * L[0] + x[1] * L[1] + x[2] * L[2])  # u_i = −L_i(k)(x̂ − x_ref)
        if not abs(rep.u - u) <= U_RTOL * max(1.0, abs(u)):
            return f"u {rep.u:.6g} is not -L_i({k})(x - x_ref) = {u:.6g}"
        return None
