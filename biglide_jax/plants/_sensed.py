"""A sensor model around any plant: encoder quantisation and held position noise."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._rows import rows
from ._base import AbstractPlant, Measurement


def _quantise(v, quantum):
    safe = jnp.where(quantum > 0, quantum, 1.0)
    return jnp.where(quantum > 0, jnp.round(v / safe) * quantum, v)


def _normal4(key, i):
    """Four standard normal draws per member from ``fold_in(key, i)``, as four rows.

    ``key`` is one PRNG key (shape (2,)) or, in the fixed-step batch driver, one per
    member (shape (B, 2)); ``i`` (the noise sample's index) broadcasts against the members
    (a per-member time gives one index per member)."""
    if key.ndim == 1 and jnp.ndim(i) == 0:
        return rows(jax.random.normal(jax.random.fold_in(key, i), (4,)))
    shape = jnp.broadcast_shapes(key.shape[:-1], jnp.shape(i))
    keys = jnp.broadcast_to(key, shape + key.shape[-1:]).reshape(-1, key.shape[-1])
    draws = jax.vmap(lambda k, j: jax.random.normal(jax.random.fold_in(k, j), (4,)))(
        keys, jnp.broadcast_to(i, shape).reshape(-1))
    return rows(draws.T.reshape((4,) + shape))


def _fold(key, stream):
    """``fold_in(key, stream)`` for one key (shape (2,)) or one per member (shape (B, 2))."""
    if key.ndim == 1:
        return jax.random.fold_in(key, stream)
    flat = key.reshape(-1, key.shape[-1])
    return jax.vmap(lambda k_: jax.random.fold_in(k_, stream))(flat).reshape(key.shape)


MOTOR_STREAM = 1  # the motor encoders' noise comes from fold_in(key, MOTOR_STREAM)


class SensedPlant(AbstractPlant):
    """``inner`` with its measured positions quantised to ``quantum`` (m) and noisy.

    The noise (standard deviation ``noise`` m on each measured coordinate) is redrawn
    every ``1/noise_rate`` s from ``fold_in(key, floor(t * noise_rate))``, so a rollout is
    deterministic given its key. Velocities are left exact (a velocity estimate from
    quantised positions is a controller matter). Quantisation and noise are
    discontinuous in time and state: adaptive solvers step down at each jump, so a sampled
    controller (``sample_rate``) is the natural partner.

    Each encoder has its own noise stream: the link side draws from ``key``, the motor
    encoders from ``fold_in(key, MOTOR_STREAM)``. With the ``both`` measurement the link
    fields are therefore exactly what ``link`` gives and the motor fields (``qa``) exactly
    what ``motor`` gives as ``q``, quantisation and noise included.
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

    def prepare(self):
        return dict(inner=self.inner.prepare(), quantum=self.quantum, noise=self.noise,
                    noise_rate=self.noise_rate, key=self.key)

    def field(self, k, x, force):
        return self.inner.field(k["inner"], x, force)

    def sense(self, k, t, x):
        m = self.inner.sense(k["inner"], t, x)
        i = jnp.floor(t * k["noise_rate"]).astype(jnp.int32)
        motor_only = getattr(self.inner, "measurement", "link") == "motor"
        key_m = _fold(k["key"], MOTOR_STREAM)
        n = _normal4(key_m if motor_only else k["key"], i)
        noisy = [_quantise(v, k["quantum"]) + k["noise"] * n_ for v, n_ in zip(m.P + m.q, n)]
        if not m.has_motor:
            return Measurement(tuple(noisy[:2]), m.dP, tuple(noisy[2:]), m.dq)
        # the motor encoders as the motor measurement reads them (its q: draws 2 and 3)
        nm = _normal4(key_m, i)[2:]
        qa = tuple(_quantise(v, k["quantum"]) + k["noise"] * n_ for v, n_ in zip(m.qa, nm))
        return Measurement(tuple(noisy[:2]), m.dP, tuple(noisy[2:]), m.dq, qa, m.dqa)

    def pose(self, k, x):
        return self.inner.pose(k["inner"], x)

    def carts(self, k, x):
        return self.inner.carts(k["inner"], x)

    def flags(self, k, x):
        return self.inner.flags(k["inner"], x)

    def margin(self, k, x):
        return self.inner.margin(k["inner"], x)

    def nearest_limit(self, k, x):
        return self.inner.nearest_limit(k["inner"], x)

    def rest_state(self, P0):
        return self.inner.rest_state(P0)

    def holding_force(self, P0):
        return self.inner.holding_force(P0)

    def for_root_solve(self):
        return self.inner.for_root_solve()
