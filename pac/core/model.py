"""AUV heading model of paper §II, eq. (1)–(2), and its exact discretization.

G(s) = K1·K2 / ((T s + 1)(J s + C) s) with states x = [heading ψ, rate, angular acceleration]:

    ẋ = A x + B u + Γ w,   A = [[0, 1, 0], [0, 0, 1], [0, -M, -N]],   B = [0, 0, K]ᵀ
    K = K1K2 / (T J),  M = C / (T J),  N = (T C + J) / (T J)
    z(k) = H x(k) + v(k),  H = [1, 0, 0]

The discrete model (paper eq. 3) is x(k+1) = Φ x(k) + G u(k) + w(k), with (Φ, G) the exact
zero-order-hold discretization of (A, B) and w(k) scalar white noise of variance Q entering the
acceleration channel, so that Q_d = Q·ΓΓᵀ (docs/model-assumptions.md). An optional actuator
limit saturates the control the vehicle applies (:func:`saturate`).

These matrices are the built-in family ``auv-heading`` (:func:`pac.core.vehicles.auv_heading`);
:func:`discretize_zoh` discretizes any family's (:mod:`pac.core.linear_model`, docs/models.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from pac.core import Array

STATE_DIM = 3
#: Measurement matrix H (1, 3) of eq. (2): only the heading is measured.
MEASUREMENT_MATRIX = np.array([[1.0, 0.0, 0.0]])
#: Channel through which the scalar plant noise enters the state (the angular acceleration).
NOISE_INPUT = np.array([0.0, 0.0, 1.0])



def continuous_matrices(
    J: ArrayLike, C: ArrayLike, T: float, gain: float
) -> tuple[Array, Array]:
    """Continuous-time (A, B) of eq. (2), vectorized over any shape of J and C.

    Parameters
    ----------
    J, C
        Moment of inertia and linearized damping; broadcast together to shape ``(...)``.
    T
        Propeller time constant [s].
    gain
        K1·K2, the product of the actuator gains.

    Returns
    -------
    A : (..., 3, 3)
    B : (..., 3)
    """
    J, C = np.broadcast_arrays(np.asarray(J, dtype=float), np.asarray(C, dtype=float))
    K = gain / (T * J)
    M = C / (T * J)
    N = (T * C + J) / (T * J)
    A = np.zeros((*J.shape, 3, 3))
    A[..., 0, 1] = 1.0
    A[..., 1, 2] = 1.0
    A[..., 2, 1] = -M
    A[..., 2, 2] = -N
    B = np.zeros((*J.shape, 3))
    B[..., 2] = K
    return A, B


#: Coefficients of the degree-13 Padé approximant of eˣ and the 1-norm up to which it is
#: accurate to double precision (Higham, "The scaling and squaring method for the matrix
#: exponential revisited", SIAM J. Matrix Anal. Appl. 26(4), 2005, table 2.3 and eq. 2.3).
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def expm(M: ArrayLike) -> Array:
    """Matrix exponential e^M, batched over leading axes: scaling and squaring with the
    degree-13 Padé approximant (Higham 2005), the method of ``scipy.linalg.expm``, which the
    tests use as the reference. Written here because importing scipy.linalg costs every
    process of the loop about 0.3 s of CPU at start-up."""
    M = np.asarray(M, dtype=float)
    n = M.shape[-1]
    norm = np.abs(M).sum(axis=-2).max(axis=-1)  # the 1-norm of each matrix
    squarings = np.ceil(np.log2(np.maximum(norm, 1e-300) / _THETA13)).clip(0).astype(int)
    X = M / np.exp2(squarings)[..., None, None]
    b, eye = _PADE13, np.eye(n)
    X2 = X @ X
    X4 = X2 @ X2
    X6 = X4 @ X2
    U = X @ (X6 @ (b[13] * X6 + b[11] * X4 + b[9] * X2)
             + b[7] * X6 + b[5] * X4 + b[3] * X2 + b[1] * eye)
    V = X6 @ (b[12] * X6 + b[10] * X4 + b[8] * X2) + b[6] * X6 + b[4] * X4 + b[2] * X2 \
        + b[0] * eye
    E: Array = np.linalg.solve(V - U, V + U)
    for i in range(int(squarings.max(initial=0))):
        more = squarings > i
        E[more] = E[more] @ E[more]
    return E


def discretize_zoh(A: ArrayLike, B: ArrayLike, dt: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretization, batched over leading axes.

    Uses the block-matrix exponential expm([[A, B], [0, 0]]·dt) = [[Φ, G], [0, 1]].
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[-1]
    lead = A.shape[:-2]
    block = np.zeros((*lead, n + 1, n + 1))
    block[..., :n, :n] = A * dt
    block[..., :n, n] = B * dt
    E = expm(block)
    return E[..., :n, :n], E[..., :n, n]


def discrete_model(
    J: ArrayLike, C: ArrayLike, T: float, gain: float, dt: float
) -> tuple[Array, Array]:
    """(Φ, G) of eq. (3) for each (J, C): shapes ``(..., 3, 3)`` and ``(..., 3)``."""
    return discretize_zoh(*continuous_matrices(J, C, T, gain), dt)


def saturate(u: ArrayLike, u_max: float | None, *, out: Array | None = None) -> Array:
    """The control the actuator applies: clip(u, −u_max, u_max), elementwise.

    The paper's model (eq. 3) has no actuator limit; a scenario may set one
    (``[plant] u_max``). Both the engine and the simulated vehicle call this function, so the
    applied u(k) entering x(k+1) = Φ x(k) + G u(k) + w(k), the filters' prediction and the
    eq. (4) cost is the saturated one.

    Parameters
    ----------
    u
        Commanded control(s) [V], any shape.
    u_max
        Actuator limit [V], > 0; ``None`` for none (the paper's case).
    out
        Where to write the result (may be ``u`` itself).

    Returns
    -------
    The applied control(s), same shape as ``u``; ``u`` itself as an array (or copied into
    ``out``) when ``u_max`` is None (no arithmetic, so an unlimited run is bit-identical to
    one without this call).
    """
    if u_max is None:
        if out is None:
            return np.asarray(u, dtype=float)
        out[...] = u
        return out
    applied: Array = np.clip(np.asarray(u, dtype=float), -u_max, u_max, out=out)
    return applied


def process_noise(Q: float) -> Array:
    """Q_d = Q·ΓΓᵀ: scalar noise of variance Q on the acceleration channel, per tick."""
    return Q * np.outer(NOISE_INPUT, NOISE_INPUT)
