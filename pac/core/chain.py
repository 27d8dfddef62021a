"""What a hypothesis's filter reports for tick k from x̂_i(k−1|k−1) (docs/architecture.md §4).

Given the filter's previous estimate (or the prior at k = 0), z(k), u(k−1), ψ_cmd(k) and the
hypothesis's offline quantities (``pac.core.bank``: P_i(k−1|k−1), which depends on no
measurement), the report of tick k is determined: x̂_i(k|k), ℓ_i(k) (eq. 7) and
u_i(k) = −L_i(k)(x̂_i − x_ref(k)). These are the worker's own functions (``kalman.step``,
``lqg.control``), vectorized over a stack of candidate previous estimates (the chain, or the
fused states a restarted worker may hand off from), so that fusion can check a report exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pac.core import kalman, lqg, model

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Expected:
    """The reports of one tick that each candidate previous estimate leads to (m of them)."""

    x: Array  # (m, 3) x̂_i(k|k)
    loglik: Array  # (m,) ℓ_i(k)
    u: Array  # (m,) u_i(k)


def expected_reports(x_prev: Array, P_prev: Array, z: float, u_prev: float, psi_cmd: float,
                     Phi: Array, G: Array, Qd: Array, R: float, L: Array, *,
                     first: bool) -> Expected:
    """The report of tick k from each row of ``x_prev (m, 3)`` (x̂_i(k−1|k−1); at k = 0,
    ``first``, the prior x̂₀ and ``P_prev`` = P₀), with ``P_prev`` = P_i(k−1|k−1), z(k),
    u(k−1) and L_i(k)."""
    x, _, ll = kalman.step(np.asarray(x_prev, dtype=float), P_prev, z, u_prev, Phi, G, Qd,
                           model.MEASUREMENT_MATRIX, R, first=first)
    u = lqg.control(x, L, np.array([psi_cmd, 0.0, 0.0]))
    return Expected(x=x, loglik=np.asarray(ll, dtype=float).reshape(-1), u=u)
