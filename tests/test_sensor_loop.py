"""The sensor model inside a sampled closed loop: what the controller saw, recovered.

A joint-space P controller (``pid-joint`` with ``gd = gi = 0``, different ``gp`` per
axis) on the rigid plant, sampled at 1 kHz: its force is ``gp (IGM(P_d) - q_hat)``, and
the rollout records the force and the true pose at every sample instant, so
``q_hat = IGM(P_d) - Gamma / gp`` is what the controller was given there, to rounding.

* Quantised encoders: both carts' ``q_hat`` are whole multiples of the quantum, within
  half a quantum of the true ``IGM(P)`` (rounding, not truncation), and the
  quantisation acted (errors well away from zero occur).
* Noise: over 1 s (1000 draws per encoder) ``q_hat - q`` has a standard deviation
  within 10 % of the set value on each encoder, a mean within four standard errors of
  zero, and the two encoders' draws are uncorrelated.

(The criteria of quantised sampled loops are compared with the NumPy reference model in
``tests/test_reference_loops.py``.)
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

PARAMS = bj.paper_params()
P0 = (0.0, 0.05)
RATE = 1000.0
HORIZON = 1.0  # s: both tests share one compiled rollout
ROLLOUT = eqx.filter_jit(bj.rollout)


def _recovered(quantum, noise, horizon):
    ctrl = bj.make_controller("pid-joint", PARAMS)
    g = ctrl.default_gains(10.0, jnp.asarray(P0))
    gp = np.asarray(g.gp) * np.array([0.8, 1.3])
    gains = bj.PIDGains(gp=jnp.asarray(gp), gd=jnp.zeros(2), gi=jnp.zeros(2))
    plant = bj.SensedPlant(bj.RigidPlant(PARAMS, 0.0), quantum=quantum, noise=noise,
                           noise_rate=RATE, key=jax.random.PRNGKey(11))
    r = ROLLOUT(plant, ctrl, gains, bj.Hold(P0, horizon=horizon), start="rest",
                sample_rate=RATE, n_save=1)
    assert int(r.failure) == 0
    P, F = np.asarray(r.P), np.asarray(r.force)
    assert P.shape == (int(round(horizon * RATE)), 2)
    q_true = np.asarray(jax.vmap(lambda p: bj.igm(PARAMS, p))(jnp.asarray(P)))
    q_ref = np.asarray(bj.igm(PARAMS, jnp.asarray(P0)))
    return q_ref - F / gp, q_true


def test_both_encoders_quantised_in_the_loop():
    quantum = 1e-4
    q_hat, q_true = _recovered(quantum, 0.0, HORIZON)
    steps = q_hat / quantum
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    err = q_hat - q_true
    assert np.max(np.abs(err)) <= 0.5 * quantum * (1 + 1e-6)
    for axis in range(2):
        assert np.sum(np.abs(err[:, axis]) > 0.3 * quantum) >= 20, "quantisation never acted"
        assert np.ptp(q_true[:, axis]) > 10 * quantum  # the carts moved over many steps


def test_encoder_noise_statistics_in_the_loop():
    sigma = 2e-5
    q_hat, q_true = _recovered(0.0, sigma, HORIZON)
    n = q_hat - q_true
    N = n.shape[0]
    for axis in range(2):
        assert np.std(n[:, axis]) == pytest.approx(sigma, rel=0.1)
        assert abs(np.mean(n[:, axis])) <= 4 * sigma / np.sqrt(N)
    assert abs(np.corrcoef(n[:, 0], n[:, 1])[0, 1]) < 4 / np.sqrt(N)
