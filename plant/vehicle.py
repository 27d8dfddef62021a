"""The simulated vehicle: the true dynamics of the scenario's model, tick by tick.

It draws exactly the noise of run ``run_index`` of ``pac simulate`` with the same seed
(``pac.engine.loops.draw_noise``), so a fault-free lockstep run reproduces the in-process engine.
Past the scenario's end (a launched plant keeps going) it continues with the last segment's
model, fresh noise from a generator derived from the same seed, and the last command.
With the scenario's actuator limit ``u_max`` it applies clip(u, −u_max, u_max)
(:func:`pac.core.model.saturate`, as the engine does) and reports that as ``u_prev``.

The model is the scenario's (docs/models.md): the linear model of the true θ(k) discretized as
the bank's (:func:`pac.core.bank.discrete_model`), or the nonlinear truth ``[plant] truth``
integrated as the engine integrates it (:func:`pac.core.family.nonlinear_step`), with the
linear model's process noise either way.
"""

from __future__ import annotations

import numpy as np

from pac.core import Array, bank, family, kalman, model
from pac.core.scenario import Scenario
from pac.engine.loops import draw_noise, psd_sqrt


class Vehicle:
    """x(k+1) = Φ_true(k) x(k) + G_true(k) u(k) + w(k) (or the nonlinear truth's step plus
    w(k));  z(k) = H x(k) + v(k).

    u(k) is the applied control, :meth:`actuator` of the commanded one."""

    def __init__(self, sc: Scenario, seed: int, run_index: int = 0) -> None:
        self.scenario = sc
        noise = draw_noise(sc, seed, range(run_index, run_index + 1))
        self.x = noise.x0[0].copy()
        self._w, self._v = noise.w[0], noise.v[0]
        self._extra = np.random.default_rng([seed, run_index, 1])
        self.J_true = sc.true_parameters()[0]
        names = sc.model.parameters
        self._theta = [dict(zip(names, row, strict=True)) for row in sc.true_theta().tolist()]
        thetas = [tuple(row) for row in sc.true_theta().tolist()]
        models = {th: bank.discrete_model(sc, th) for th in sorted(set(thetas))}
        self._model = [models[th] for th in thetas]
        self._true_theta = np.array(thetas)
        self._nonlinear = None if sc.model.truth is None else family.nonlinear_step(sc)
        self._H = bank.measurement_matrix(sc)
        self._G = family.noise_input(sc)
        q = self._G.shape[1]
        self._noise_root = (None if q == 1 and sc.Q_matrix is None
                            else np.sqrt(sc.Q) * np.eye(q) if sc.Q_matrix is None
                            else psd_sqrt(np.array(sc.Q_matrix)))
        self._measurement_root = (None if sc.R_matrix is None
                                  else psd_sqrt(np.array(sc.R_matrix)))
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

    def _noise(self, k: int) -> tuple[Array, Array]:
        if k < len(self._v):
            return self._w[k], self._v[k]
        sc = self.scenario
        if self._noise_root is None:  # scalar noise on one channel (the paper's)
            w = np.sqrt(sc.Q) * self._extra.standard_normal() * self._G[:, 0]
        else:
            w = self._G @ (self._noise_root @ self._extra.standard_normal(self._G.shape[1]))
        p = self._H.shape[0]
        if self._measurement_root is None:
            return w, np.sqrt(sc.R) * self._extra.standard_normal(p)
        return w, self._measurement_root @ self._extra.standard_normal(p)

    def measure(self) -> tuple[float, ...]:
        """z(k) of the current tick, its p outputs. Call once per tick, before
        :meth:`apply`."""
        w, v = self._noise(self.k)
        self._pending_w = w
        if len(v) == 1:  # one output: the scalar product of the engine
            return (float(self.x @ self._H[0] + v[0]),)
        return tuple((self._H @ self.x + v).tolist())

    def actuator(self, u: float) -> float:
        """The control the actuator applies for a commanded ``u``: saturated by ``u_max``."""
        return float(model.saturate(u, self.scenario.u_max))

    def apply(self, u: float) -> None:
        """Apply the commanded u(k), saturated (:meth:`actuator`), over [k, k+1) and advance
        to tick k+1; ``u_prev`` becomes the applied value."""
        i = min(self.k, len(self._model) - 1)
        u = self.actuator(u)
        if self._nonlinear is None:
            Phi, G = self._model[i]
            x_next = kalman.predict_mean(self.x, Phi, G, u)
        else:
            x_next = self._nonlinear(self.x[None], np.array([u]), self._true_theta[i])[0]
        self.x = x_next + self._pending_w
        self.u_prev = u
        self.k += 1
