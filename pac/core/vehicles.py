"""The built-in model families (docs/models.md): factories ``f(theta, plant) -> LinearModel``
and nonlinear truths ``dxdt(x, u, theta, plant)``, named in a scenario's ``[model] factory``
and ``[plant] truth`` by the names of :data:`pac.core.linear_model.BUILTIN_FACTORIES` and
:data:`pac.core.linear_model.BUILTIN_TRUTHS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pac.core import Array, model
from pac.core.linear_model import LinearModel


def auv_heading(theta: Mapping[str, float], plant: Mapping[str, Any]) -> LinearModel:
    """The paper's heading model (§II, eq. 1–2; :mod:`pac.core.model`): θ = (J, C), the plant
    table gives the propeller time constant T and the gain K1·K2. The matrices are
    :func:`pac.core.model.continuous_matrices`' (the same arithmetic, so sim1–sim4 keep
    their numbers to the bit)."""
    A, b = model.continuous_matrices(theta["J"], theta["C"], plant["T"], plant["gain"])
    return LinearModel(A=A, B=b[:, None], G=model.NOISE_INPUT[:, None],
                       H=model.MEASUREMENT_MATRIX,
                       states=("heading", "rate", "acceleration"),
                       units=("deg", "deg/s", "deg/s²"), reference="heading",
                       control_unit="V")


def auv_heading_nonlinear(x: Array, u: Array, theta: Mapping[str, float],
                          plant: Mapping[str, Any]) -> Array:
    """The paper's heading dynamics with quadratic yaw damping and rudder saturation, the
    nonlinear truth ``auv-heading-nonlinear`` (docs/models.md, "A nonlinear truth"):

        J ṙ + C r + C_q r|r| = τ,   T τ̇ + τ = K1K2 · clip(u, −u_sat, u_sat)

    in the states x = [ψ, r, ṙ] of eq. (2), so that with ``C_q = 0`` and no saturation it is
    the linear model exactly: differentiating the first equation and eliminating τ,

        r̈ = (K1K2 clip(u) − J ṙ − C r − C_q r|r|) / (T J) − (C + 2 C_q |r|) ṙ / J.

    ``plant`` gives T, gain, ``C_quadratic`` (C_q [lb·ft²/deg], default 0) and
    ``u_saturation`` (u_sat [V], default none). Vectorized over the leading axes of
    ``x (..., 3)`` and ``u (...)``."""
    J, C = theta["J"], theta["C"]
    T, gain = float(plant["T"]), float(plant["gain"])
    Cq = float(plant.get("C_quadratic", 0.0))
    u_sat = plant.get("u_saturation")
    u_applied = u if u_sat is None else np.clip(u, -float(u_sat), float(u_sat))
    r, a = x[..., 1], x[..., 2]
    jerk = ((gain * u_applied - J * a - C * r - Cq * r * np.abs(r)) / (T * J)
            - (C + 2.0 * Cq * np.abs(r)) * a / J)
    out: Array = np.stack([r, a, jerk], axis=-1)
    return out


#: REMUS 100 coefficients of Prestero (2001), "Verification of a six-degree of freedom
#: simulation model for the REMUS autonomous underwater vehicle", MS thesis, MIT/WHOI,
#: tables of appendix C: pitch added mass M_q̇ [kg·m²/rad], the added-mass cross term and
#: fin lift M_uq [kg·m/rad], the fin lift moment M_uuδs [kg/rad], the weight W [N], the
#: centre of gravity below the centre of buoyancy z_g [m], the pitch inertia I_yy [kg·m²],
#: and the nominal forward speed U [m/s] of its linearized depth-plane model (§5.2).
REMUS_PRESTERO_2001 = {"Iyy": 3.45, "zg": 1.96e-2, "Mqdot": -4.88, "Muq": -2.00,
                       "Muuds": -6.15, "W": 299.0, "U": 1.54}


def remus_pitch(theta: Mapping[str, float], plant: Mapping[str, Any]) -> LinearModel:
    """Prestero's (2001, §5.2) simplified linear depth-plane model of the REMUS 100 AUV at
    forward speed U, heave velocity neglected: states x = [q, θ, z] (pitch rate, pitch,
    depth, positive down), control the stern-plane angle δs [rad], depth measured:

        (I_yy − M_q̇) q̇ = M_uq U q − z_g W θ + M_uuδs U² δs,   θ̇ = q,   ż = −U θ.

    θ = (I_yy, z_g): a payload changes the pitch inertia and moves the centre of gravity;
    ``plant`` gives U, W, M_q̇, M_uq and M_uuδs (defaults :data:`REMUS_PRESTERO_2001`) and
    ``measure``, the measured states in order, comma-separated (default ``"depth"``: the
    depth cell alone; ``"depth,pitch"`` adds the attitude sensor's pitch, p = 2). The plant
    noise enters the pitch-rate equation."""
    c = {**REMUS_PRESTERO_2001, **{k: float(v) for k, v in plant.items()
                                   if k in REMUS_PRESTERO_2001}}
    Iyy, zg, U = theta["Iyy"], theta["zg"], c["U"]
    states = ("pitch_rate", "pitch", "depth")
    measured = [m.strip() for m in str(plant.get("measure", "depth")).split(",")]
    if not measured or any(m not in states for m in measured) or len(set(measured)) < len(
            measured):
        raise ValueError(f"plant.measure = {plant.get('measure')!r}: must name distinct "
                         f"states of {states}, comma-separated")
    inertia = Iyy - c["Mqdot"]
    return LinearModel(
        A=[[c["Muq"] * U / inertia, -zg * c["W"] / inertia, 0.0],
           [1.0, 0.0, 0.0],
           [0.0, -U, 0.0]],
        B=[[c["Muuds"] * U * U / inertia], [0.0], [0.0]],
        G=[[1.0], [0.0], [0.0]],
        H=[[1.0 if s == name else 0.0 for s in states] for name in measured],
        states=states, units=("rad/s", "rad", "m"), reference="depth",
        control_unit="rad")  # the stern-plane angle δs
