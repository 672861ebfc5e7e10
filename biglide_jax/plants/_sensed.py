"""A sensor model around any plant: encoder quantisation and held position noise."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._base import AbstractPlant, Measurement


class SensedPlant(AbstractPlant):
    """``inner`` with its measured positions quantised to ``quantum`` (m) and noisy.

    The noise (standard deviation ``noise`` m on each measured coordinate) is redrawn
    every ``1/noise_rate`` s from ``fold_in(key, floor(t * noise_rate))``, so a rollout is
    deterministic given its key. Velocities are left exact (a velocity estimate from
    quantised positions is a controller matter). Quantisation and noise are
    discontinuous in time and state: adaptive solvers step down at each jump, so a sampled
    controller (``sample_rate``) is the natural partner.
    """

    inner: AbstractPlant
    quantum: jnp.ndarray
    noise: jnp.ndarray
    noise_rate: jnp.ndarray
    key: jnp.ndarray

    def __init__(self, inner, quantum=0.0, noise=0.0, noise_rate=1000.0, key=None):
        self.inner = inner
        self.params = inner.params
        self.dm = inner.dm
        self.quantum = jnp.asarray(quantum, dtype=float)
        self.noise = jnp.asarray(noise, dtype=float)
        self.noise_rate = jnp.asarray(noise_rate, dtype=float)
        self.key = jax.random.PRNGKey(0) if key is None else key

    @property
    def n_pos(self):
        return self.inner.n_pos

    def _sense(self, x):
        q = jnp.where(self.quantum > 0, jnp.round(x / jnp.where(self.quantum > 0, self.quantum, 1.0))
                      * self.quantum, x)
        return q

    def measure_at(self, t, state):
        m = self.inner.measure(state)
        k = jax.random.fold_in(self.key, jnp.floor(t * self.noise_rate).astype(jnp.int32))
        n = self.noise * jax.random.normal(k, (4,))
        return Measurement(self._sense(m.P) + n[:2], m.dP, self._sense(m.q) + n[2:], m.dq)

    def measure(self, state):
        return self.measure_at(0.0, state)

    def vector_field(self, state, force):
        return self.inner.vector_field(state, force)

    def end_effector(self, state):
        return self.inner.end_effector(state)

    def actuator_positions(self, state):
        return self.inner.actuator_positions(state)

    def rest_state(self, P0):
        return self.inner.rest_state(P0)

    def holding_force(self, P0):
        return self.inner.holding_force(P0)

    def for_root_solve(self):
        return self.inner.for_root_solve()

    def failure_flags(self, state):
        return self.inner.failure_flags(state)
