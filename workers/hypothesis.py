"""One hypothesis filter of the bank: the worker's logic, free of any transport.

Per tick (docs/architecture.md §4): predict with the control the plant applied, u(k−1), update with
z(k), innovation log-likelihood ℓ_i(k) (eqs. 7–9) and the separation control u_i(k) = −L_i(k)(x̂ −
x_ref(k)). The covariance P_i(k|k), the Kalman gain and S_i(k) depend on no measurement (paper
§V): they are the hypothesis's offline sequences (``pac.core.bank``), so a tick is the affine map
of ``pac.core.chain.expected_report`` on plain floats — the function fusion checks every report
with, so the maths is written once and a report is exactly what fusion expects. It equals
``pac.core.kalman.step`` on numpy arrays to rounding (tests/unit/test_kalman.py) at a fifteenth of
its cost (docs/benchmarks.md, "Cheap messages"). A hand-off takes the fused estimate x̂(j|j) of
the fusion service and keeps the offline covariance: the restarted filter is the one that would
have been running all along, but for its estimate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from pac.core import bank, chain
from pac.core.scenario import Hypothesis, Scenario

Matrix = tuple[chain.Vec, ...]


@dataclass(frozen=True)
class FilterOutput:
    """The filter's tick k: ℓ_i(k), u_i(k), x̂_i(k|k) and P_i(k|k) symmetrized, as reported."""

    k: int
    loglik: float
    u: float
    x: chain.Vec
    P: Matrix


class HypothesisFilter:
    """The Kalman filter and LQ controller of one hypothesis θ_i of the scenario's model."""

    def __init__(self, sc: Scenario, hypothesis: Hypothesis,
                 offline: bank.HypothesisSequences) -> None:
        self.scenario = sc
        self.hypothesis = hypothesis
        self.offline = offline
        self.model = chain.hypothesis_model(sc, hypothesis.theta, offline)
        self._P: list[Matrix] = offline.reported_covariances()
        self.k: int | None = None  # last tick filtered
        self.x: chain.Vec = tuple(float(v) for v in sc.x0_hat)
        self._theta = sc.model.theta(hypothesis.theta)  # once: every report carries it

    @property
    def theta(self) -> dict[str, float]:
        """θ_i by name, as the report carries it."""
        return self._theta

    def can_step(self, k: int) -> bool:
        """True when the filter holds x̂(k−1|k−1) (or k = 0 from the prior)."""
        return (k == 0 and self.k is None) or self.k == k - 1

    def hand_off(self, k: int, x: Sequence[float]) -> None:
        """Continue from the fused estimate x̂(k|k) (the fusion service's state queryable)
        with this hypothesis's offline covariance P_i(k|k)."""
        self.k, self.x = k, tuple(float(v) for v in x)

    def covariance(self, k: int) -> Matrix:
        """P_i(k|k), symmetrized (past the offline sequence its last value holds)."""
        return self._P[min(k, len(self._P) - 1)]

    def step(self, k: int, z: float | Sequence[float], u_applied: float, psi_cmd: float
             ) -> FilterOutput:
        """Filter z(k) (a number for one output, or its p outputs) given u(k−1) =
        ``u_applied``; requires :meth:`can_step`."""
        if not self.can_step(k):
            raise ValueError(f"filter holds tick {self.k}, cannot step to tick {k}")
        outputs = (z,) if isinstance(z, float | int) else z
        x, loglik, u = chain.expected_report(self.model, k, self.x, outputs, u_applied, psi_cmd)
        self.k, self.x = k, x
        return FilterOutput(k=k, loglik=loglik, u=u, x=x, P=self.covariance(k))

