"""One hypothesis filter of the bank: the worker's logic, free of any transport.

Per tick (docs/architecture.md §4): predict with the control the plant applied, u(k−1), update with
z(k),
innovation log-likelihood ℓ_i(k) (eqs. 7–9) and the separation control u_i(k) = −L_i(k)(x̂ −
x_ref(k)). The filter carries its own covariance online (it equals the offline sequence of
``pac.core.bank`` while it runs undisturbed). A hand-off takes the fused estimate x̂(j|j) of the
fusion service and the hypothesis's own offline covariance P_i(j|j), which depends on no
measurement (paper §V): the restarted filter is the one that would have been running all
along, but for its estimate — and fusion can check every report's P exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pac.core import bank, kalman, lqg, model
from pac.core.scenario import Hypothesis, Scenario

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FilterOutput:
    k: int
    loglik: float
    u: float
    x: Array
    P: Array


class HypothesisFilter:
    """The Kalman filter and LQ controller of one hypothesis θ_i = (J_i, C_i)."""

    def __init__(self, sc: Scenario, hypothesis: Hypothesis,
                 offline: bank.HypothesisSequences) -> None:
        self.scenario = sc
        self.hypothesis = hypothesis
        Phi, G = model.discrete_model(hypothesis.J, hypothesis.C, sc.T, sc.gain, sc.dt)
        self.Phi, self.G = Phi, G
        self.Qd = bank.noise_covariance(sc)
        # Finite-horizon gains over the scenario (paper eq. 4), the DARE gain past its end.
        self.offline = offline
        self.k: int | None = None  # last tick filtered
        self.x = np.asarray(sc.x0_hat, dtype=float)
        self.P = np.array(sc.P0, dtype=float)

    @property
    def theta(self) -> dict[str, float]:
        return {"J": self.hypothesis.J, "C": self.hypothesis.C}

    def can_step(self, k: int) -> bool:
        """True when the filter holds x̂(k−1|k−1) (or k = 0 from the prior)."""
        return (k == 0 and self.k is None) or self.k == k - 1

    def hand_off(self, k: int, x: Array) -> None:
        """Continue from the fused estimate x̂(k|k) (the fusion service's state queryable)
        with this hypothesis's offline covariance P_i(k|k)."""
        self.k, self.x = k, np.array(x, dtype=float)
        self.P = np.array(self.offline.covariance(k), dtype=float)

    def step(self, k: int, z: float, u_applied: float, psi_cmd: float) -> FilterOutput:
        """Filter z(k) given u(k−1) = ``u_applied``; requires :meth:`can_step`."""
        if not self.can_step(k):
            raise ValueError(f"filter holds tick {self.k}, cannot step to tick {k}")
        x, P, ll = kalman.step(
            self.x, self.P, z, u_applied, self.Phi, self.G, self.Qd,
            model.MEASUREMENT_MATRIX, self.scenario.R, first=(k == 0),
        )
        self.k, self.x, self.P = k, x, P
        u = lqg.control(x, self.offline.gain(k), np.array([psi_cmd, 0.0, 0.0]))
        return FilterOutput(k=k, loglik=float(ll), u=float(u), x=x, P=P)
