r"""Sliding mode controllers: classical (``smc``) and backstepping (``smc-bs``, eqs. 16-29).

``smc``: :math:`e = \hat P - P_d`, :math:`S = \dot e + \lambda_s e`,
:math:`\Gamma = M(\ddot P_d - \lambda_s \dot e - k_s S - \eta\,\mathrm{sgn}(S)) + N`.
Nominal error dynamics :math:`\dot S = -k_s S - \eta\,\mathrm{sgn}(S)`, poles
:math:`-\lambda_s` and :math:`-k_s`; pole placement puts both at :math:`-\omega`.

``smc-bs``: :math:`e = \hat P - P_d`, :math:`S = \dot e + K e`,
:math:`\Gamma = M(\hat P)\psi + N(\hat P, \dot{\hat P})`,
:math:`\psi = \ddot P_d - K\dot e - e - \gamma\,\mathrm{sgn}(S) - \beta S`. Nominal error
dynamics :math:`\dot e = S - K e`, :math:`\dot S = -e - \beta S - \gamma\,\mathrm{sgn}(S)`,
whose linear part has the poles of :math:`s^2 + (K + \beta)s + (K\beta + 1)`;
:math:`K = \beta = \sqrt{\omega^2 - 1}` puts them at natural frequency :math:`\omega`.

The switching gains (``eta``, ``gamma``) must dominate the unmodelled payload's
acceleration :math:`|(J^T M)^{-1}(0, \Delta m\,g)|` (:func:`payload_demand`): for the
paper's 0.816 kg it peaks at 23.4 m/s^2 over the poses of T1-T4 (at y = 0.025, where the
operational inertia in y is smallest), so the default :data:`DEFAULT_SWITCHING_GAIN` is
40 m/s^2, a margin of 1.7; with 20 the robot sags into the low singularity at T1. ``eps`` is the width (m/s) of the ``tanh`` or ``sat``
boundary layer, :data:`DEFAULT_EPS`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._errors import GainError
from .._rows import each
from ..model._dynamics import operational_inertia
from ._base import AbstractController, Gains, computed_force, switch

DEFAULT_SWITCHING_GAIN = 40.0  # m/s^2
DEFAULT_EPS = 0.05  # m/s


def payload_demand(model, P, dm):
    """The acceleration (m/s^2, per axis) the nominal model lacks to hold payload dm at P."""
    Ms = operational_inertia(model, jnp.asarray(P, dtype=float))
    return jnp.abs(jnp.linalg.solve(Ms, jnp.array([0.0, dm * model.g])))


def _sliding(meas, ref, slope):
    """e = P^ - P_d, de, and the sliding variable S = de + slope e."""
    e = each(lambda m, r: m - r, meas.P, ref.P)
    de = each(lambda m, r: m - r, meas.dP, ref.dP)
    return e, de, each(lambda de_, k_, e_: de_ + k_ * e_, de, slope, e)


class SMCGains(Gains):
    KEYS = ("lam", "k", "eta", "eps")
    lam: jnp.ndarray
    k: jnp.ndarray
    eta: jnp.ndarray
    eps: jnp.ndarray


class SMCBSGains(Gains):
    KEYS = ("k", "beta", "gamma", "eps")
    k: jnp.ndarray
    beta: jnp.ndarray
    gamma: jnp.ndarray
    eps: jnp.ndarray


class SMC(AbstractController):
    """``smc``: classical sliding mode on the nominal model."""

    name = "smc"
    gains_type = SMCGains

    def law(self, k, meas, ref, state):
        g = k["g"]
        e, de, S = _sliding(meas, ref, g["lam"])
        v = each(lambda dd, lam, de_, k_, S_, eta, ie: dd - lam * de_ - k_ * S_
                 - eta * switch(S_, ie, self.sign),
                 ref.ddP, g["lam"], de, g["k"], S, g["eta"], g["ieps"])
        return computed_force(k["L"], meas, v), ()

    def default_gains(self, omega, P0):
        one = jnp.ones(2)
        return SMCGains(lam=omega * one, k=omega * one, eta=DEFAULT_SWITCHING_GAIN * one,
                        eps=DEFAULT_EPS * one)

    def poles(self, gains, P0):
        return np.stack([[-float(gains.lam[i]), -float(gains.k[i])] for i in range(2)]).astype(complex)


class SMCBackstepping(AbstractController):
    """``smc-bs``: the paper's backstepping sliding mode controller."""

    name = "smc-bs"
    gains_type = SMCBSGains

    def law(self, k, meas, ref, state):
        g = k["g"]
        e, de, S = _sliding(meas, ref, g["k"])
        psi = each(lambda dd, k_, de_, e_, gam, S_, ie, beta: dd - k_ * de_ - e_
                   - gam * switch(S_, ie, self.sign) - beta * S_,
                   ref.ddP, g["k"], de, e, g["gamma"], S, g["ieps"], g["beta"])
        return computed_force(k["L"], meas, psi), ()

    def default_gains(self, omega, P0):
        if omega <= 1.0:
            raise GainError(f"omega = {omega} rad/s: smc-bs pole placement needs omega > 1 "
                            "(K = beta = sqrt(omega^2 - 1))")
        kb = np.sqrt(omega**2 - 1.0) * jnp.ones(2)
        return SMCBSGains(k=kb, beta=kb, gamma=DEFAULT_SWITCHING_GAIN * jnp.ones(2),
                          eps=DEFAULT_EPS * jnp.ones(2))

    def poles(self, gains, P0):
        return np.stack([np.roots([1.0, float(gains.k[i] + gains.beta[i]),
                                   float(gains.k[i] * gains.beta[i] + 1.0)]) for i in range(2)])
