"""One hypothesis filter of the bank: the worker's logic, free of any transport.

Per tick (DESIGN §4): predict with the control the plant applied, u(k−1), update with z(k),
innovation log-likelihood ℓ_i(k) (eqs. 7–9) and the separation control u_i(k) = −L_i(k)(x̂ −
x_ref(k)). The filter carries its own covariance online (it equals the offline sequence of
``pac.bank`` while it runs undisturbed) because after a hand-off it restarts from the fused
covariance of the fusion service.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pac import bank, kalman, lqg, model
from pac.scenario import Hypothesis, Scenario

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

    def __init__(self, sc: Scenario, hypothesis: Hypothesis) -> None:
        self.scenario = sc
        self.hypothesis = hypothesis
        Phi, G = model.discrete_model(hypothesis.J, hypothesis.C, sc.T, sc.gain, sc.dt)
        self.Phi, self.G = Phi, G
        self.Qd = bank.noise_covariance(sc)
        S = sc.steps
        # Finite-horizon gains over the scenario (paper eq. 4); past its end (an open-ended
        # deployment keeps going) the steady-state DARE gain.
        self.lq_gain = bank.lq_gains(
            sc, np.broadcast_to(Phi, (1, S, 3, 3)), np.broadcast_to(G, (1, S, 3))
        )[0]
        self.lq_gain_steady = lqg.steady_state_gain(
            Phi, G, sc.state_weight * np.eye(3), sc.control_weight
        )
        self.k: int | None = None  # last tick filtered
        self.x = np.asarray(sc.x0_hat, dtype=float)
        self.P = np.array(sc.P0, dtype=float)

    @property
    def theta(self) -> dict[str, float]:
        return {"J": self.hypothesis.J, "C": self.hypothesis.C}

    def gain_at(self, k: int) -> Array:
        return self.lq_gain[k] if k < len(self.lq_gain) else self.lq_gain_steady

    def can_step(self, k: int) -> bool:
        """True when the filter holds x̂(k−1|k−1) (or k = 0 from the prior)."""
        return (k == 0 and self.k is None) or self.k == k - 1

    def hand_off(self, k: int, x: Array, P: Array) -> None:
        """Adopt a fused state x̂(k|k), P(k|k) (from the fusion service's state queryable)."""
        self.k, self.x, self.P = k, np.array(x, dtype=float), np.array(P, dtype=float)

    def step(self, k: int, z: float, u_applied: float, psi_cmd: float) -> FilterOutput:
        """Filter z(k) given u(k−1) = ``u_applied``; requires :meth:`can_step`."""
        if not self.can_step(k):
            raise ValueError(f"filter holds tick {self.k}, cannot step to tick {k}")
        x, P, ll = kalman.step(
            self.x, self.P, z, u_applied, self.Phi, self.G, self.Qd,
            model.MEASUREMENT_MATRIX, self.scenario.R, first=(k == 0),
        )
        self.k, self.x, self.P = k, x, P
        u = lqg.control(x, self.gain_at(k), np.array([psi_cmd, 0.0, 0.0]))
        return FilterOutput(k=k, loglik=float(ll), u=float(u), x=x, P=P)
