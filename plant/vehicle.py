"""The simulated vehicle: the true heading dynamics of the scenario, tick by tick.

It draws exactly the noise of run ``run_index`` of ``pac simulate`` with the same seed
(``pac.engine.simulate.draw_noise``), so a fault-free lockstep run reproduces the in-process engine.
Past the scenario's end (a launched plant keeps going) it continues with the last segment's
model, fresh noise from a generator derived from the same seed, and the last command.
With the scenario's actuator limit ``u_max`` it applies clip(u, −u_max, u_max)
(:func:`pac.core.model.saturate`, as the engine does) and reports that as ``u_prev``.
"""

from __future__ import annotations

import numpy as np

from pac.core import Array, kalman, model
from pac.core.scenario import Scenario
from pac.engine.simulate import draw_noise


class Vehicle:
    """x(k+1) = Φ_true(k) x(k) + G_true(k) u(k) + w(k);  z(k) = H x(k) + v(k).

    u(k) is the applied control, :meth:`actuator` of the commanded one."""

    def __init__(self, sc: Scenario, seed: int, run_index: int = 0) -> None:
        self.scenario = sc
        noise = draw_noise(sc, seed, range(run_index, run_index + 1))
        self.x = noise.x0[0].copy()
        self._w, self._v = noise.w[0], noise.v[0]
        self._extra = np.random.default_rng([seed, run_index, 1])
        J, C = sc.true_parameters()
        self.J_true = J
        names = sc.model.parameters
        self._theta = [dict(zip(names, row, strict=True)) for row in sc.true_theta().tolist()]
        pairs = sorted(set(zip(J.tolist(), C.tolist(), strict=True)))
        models = {p: model.discrete_model(p[0], p[1], sc.T, sc.gain, sc.dt) for p in pairs}
        self._model = [models[(j, c)] for j, c in zip(J.tolist(), C.tolist(), strict=True)]
        self._psi_cmd = sc.psi_cmd()
        self.k = 0
        self.u_prev = 0.0
        self.psi_override: float | None = None

    def J(self, k: int) -> float:
        return float(self.J_true[min(k, len(self.J_true) - 1)])

    def theta(self, k: int) -> dict[str, float]:
        """The true θ in force at tick k, by name (the last segment's past the end)."""
        return self._theta[min(k, len(self._theta) - 1)]

    def psi_cmd(self, k: int) -> float:
        if self.psi_override is not None:
            return self.psi_override
        return float(self._psi_cmd[min(k, len(self._psi_cmd) - 1)])

    def _noise(self, k: int) -> tuple[Array, float]:
        if k < len(self._v):
            return self._w[k], float(self._v[k])
        sc = self.scenario
        w = np.sqrt(sc.Q) * self._extra.standard_normal() * model.NOISE_INPUT
        return w, float(np.sqrt(sc.R) * self._extra.standard_normal())

    def measure(self) -> float:
        """z(k) of the current tick. Call once per tick, before :meth:`apply`."""
        w, v = self._noise(self.k)
        self._pending_w = w
        return float(self.x @ model.MEASUREMENT_MATRIX + v)

    def actuator(self, u: float) -> float:
        """The control the actuator applies for a commanded ``u``: saturated by ``u_max``."""
        return float(model.saturate(u, self.scenario.u_max))

    def apply(self, u: float) -> None:
        """Apply the commanded u(k), saturated (:meth:`actuator`), over [k, k+1) and advance
        to tick k+1; ``u_prev`` becomes the applied value."""
        Phi, G = self._model[min(self.k, len(self._model) - 1)]
        u = self.actuator(u)
        self.x = kalman.predict_mean(self.x, Phi, G, u) + self._pending_w
        self.u_prev = u
        self.k += 1
