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

Tuning parameterisations (:class:`SMCParameterisation`, :class:`SMCBSParameterisation`;
see :mod:`._constraint`), nominal poles as :meth:`SMC.poles` and
:meth:`SMCBackstepping.poles` compute them:

- ``smc-bs``: the linear part has the poles of ``s^2 + (K + beta) s + (K beta + 1)``.
  Both roots lie in the disk of radius ``R`` iff ``b = K beta + 1 <= R^2`` and
  ``a = K + beta <= R + b / R``; with ``K, beta > 0`` the coefficients are positive, so
  ``Re p < 0``. The raw pair ``(u_r, u_a)`` gives the split ``r = K / a`` in (0, 1) and
  ``a`` in ``(0, a_max(r)]``, where ``a_max(r)`` is the largest sum the disk allows at
  that split (:func:`._constraint.quad_sum_max`). ``gamma`` is
  ``switching_max * sigmoid(u_g)``.
- ``smc``: poles ``-lam`` and ``-k``; each is ``R * sigmoid(.)``; ``eta`` like ``gamma``.

``strict``: the smoothed switching term ``gamma tanh(S/eps)`` has the linear gain
``gamma / eps`` near ``S = 0`` (for ``sat`` the same), which adds to ``beta`` (resp.
``k``). The strict parameterisation constrains the poles with ``beta_eff = beta + gamma
/ eps`` (resp. ``k_eff = k + eta / eps``) and splits the effective gain with a fraction
``f = sigmoid(u_f)``: ``gamma = f beta_eff eps``. Both pole definitions then hold: the
linear part has ``beta < beta_eff`` (and ``K <= R``), which keeps its roots in the disk
too.

``eps`` (the tanh width, m/s) is fixed by default (:data:`DEFAULT_EPS`) and enters as an
argument; with ``tune_eps`` it is ``eps_floor + softplus(u)``, above a floor
(:data:`._constraint.DEFAULT_EPS_FLOOR`) that keeps the boundary layer's slope, and the
stiffness of the ODE, finite.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import GainError
from .._rows import each
from ..model._dynamics import operational_inertia
from ._base import AbstractController, Gains, computed_force, switch
from ._constraint import (
    DELTA, AbstractParameterisation, quad_sum_max, quadratic_roots, sig_inv, softplus_inv, unit, unit_inv,
)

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


class _SlidingParameterisation(AbstractParameterisation):
    """What both sliding mode families share: two raw columns for the linear poles, one for
    the switching gain (``strict``: the fraction ``f`` of the effective gain), and with
    ``tune_eps`` one for the tanh width."""

    has_switching = True
    linear_gains: ClassVar[str]  # the gains of the linear part, for the report
    effective_gain: ClassVar[str]  # the linear gain with the boundary layer's slope added

    @property
    def columns(self):
        base = self.base_columns
        if self.strict:
            base = base[:2] + ("f",)  # the switching gain follows from f, the effective gain and eps
        if self.tune_eps:
            base = base + ("eps",)
        return base

    def _eps(self, u, eps):
        if self.tune_eps:
            return self.eps_floor + jax.nn.softplus(u[:, self.columns.index("eps")])
        eps = DEFAULT_EPS if eps is None else eps
        return jnp.broadcast_to(jnp.asarray(eps, dtype=float), (2,))

    def _raw_row(self, d, i, R):
        row = self._pole_raw_row(d, i, R)
        if self.tune_eps:
            row.append(float(softplus_inv(max(d["eps"][i] - self.eps_floor, 1e-6))))
        return row

    @abc.abstractmethod
    def _pole_raw_row(self, d, i, R) -> list:
        """The raw row of axis ``i`` without the eps column. In strict mode gains whose
        switching gain breaks the bound (the pole-placement defaults, gamma / eps = 800 1/s)
        are first made feasible: the linear poles are kept (effective gain = linear gain)
        and half of the effective gain goes to the switching term."""

    def poles(self, gains, strict=None):
        """Nominal poles; ``strict`` (default: the parameterisation's) counts gamma/eps (eta/eps)."""
        strict = self.strict if strict is None else strict
        if not strict:
            return super().poles(gains)
        d = gains.as_dict()
        return {"nominal": np.stack([self._strict_poles(d, i) for i in range(2)])}

    @abc.abstractmethod
    def _strict_poles(self, d, i):
        """The poles of axis ``i`` with the boundary layer's slope added to the linear gain."""


class SMCParameterisation(_SlidingParameterisation):
    """``smc``: ``lam`` and ``k`` each ``R unit(.)``; ``eta`` bounded (strict: from ``f``)."""

    base_columns = ("lam", "k", "eta")
    linear_gains = "lam and k"
    effective_gain = "k + eta/eps"

    def _gains(self, u, R, eps):
        e = self._eps(u, eps)
        lam, k = R * unit(u[:, 0]), R * unit(u[:, 1])
        if self.strict:
            f = (1.0 - DELTA) * jax.nn.sigmoid(u[:, 2])  # keeps the linear gain > 0
            return SMCGains(lam=lam, k=(1.0 - f) * k, eta=f * k * e, eps=e)
        return SMCGains(lam=lam, k=k, eta=self.switching_max * jax.nn.sigmoid(u[:, 2]), eps=e)

    def _pole_raw_row(self, d, i, R):
        lam, k, eta, e = d["lam"][i], d["k"][i], d["eta"][i], d["eps"][i]
        keff = k + eta / e if self.strict else k
        if self.strict and keff > R:
            keff, f = k, 0.5
        else:
            f = (eta / e) / keff if keff > 0 else 0.5
        row = [unit_inv(lam / R), unit_inv(min(keff / R, 1.0))]
        return row + ([sig_inv(f / (1 - DELTA))] if self.strict else [sig_inv(eta / self.switching_max)])

    def _strict_poles(self, d, i):
        return np.array([-d["lam"][i], -(d["k"][i] + d["eta"][i] / d["eps"][i])], dtype=complex)


class SMCBSParameterisation(_SlidingParameterisation):
    """``smc-bs``: the split ``r = K / (K + beta)`` and the sum ``K + beta`` up to the disk's
    bound at that split; ``gamma`` bounded (strict: from ``f``)."""

    base_columns = ("r", "a", "gamma")
    linear_gains = "K and beta"
    effective_gain = "beta + gamma/eps"

    def _gains(self, u, R, eps):
        e = self._eps(u, eps)
        r = DELTA + (1.0 - 2.0 * DELTA) * jax.nn.sigmoid(u[:, 0])
        a = quad_sum_max(r, R) * unit(u[:, 1])
        K, beta_lin = r * a, (1.0 - r) * a
        if self.strict:
            # (K, beta_eff) in the disk; K <= R as well (it can exceed R by up to 1/R when
            # beta_eff is small), so that the linear part (K, beta < beta_eff) stays in it too
            K = jnp.minimum(K, R)
            f = (1.0 - DELTA) * jax.nn.sigmoid(u[:, 2])  # keeps the linear gain > 0
            return SMCBSGains(k=K, beta=(1.0 - f) * beta_lin, gamma=f * beta_lin * e, eps=e)
        return SMCBSGains(k=K, beta=beta_lin, gamma=self.switching_max * jax.nn.sigmoid(u[:, 2]), eps=e)

    def _pole_raw_row(self, d, i, R):
        K, beta, gamma, e = d["k"][i], d["beta"][i], d["gamma"][i], d["eps"][i]
        beff = beta + gamma / e if self.strict else beta
        if self.strict and not _smcbs_ok(K, beff, self.radius):
            beff = beta
            f = 0.5
        else:
            f = (gamma / e) / beff if beff > 0 else 0.5
        a = K + beff
        r = K / a
        amax = float(quad_sum_max(r, R))
        row = [sig_inv((r - DELTA) / (1 - 2 * DELTA)), unit_inv(min(a / amax, 1.0))]
        return row + ([sig_inv(f / (1 - DELTA))] if self.strict else [sig_inv(gamma / self.switching_max)])

    def _strict_poles(self, d, i):
        return quadratic_roots(d["k"][i] + d["beta"][i] + d["gamma"][i] / d["eps"][i],
                               d["k"][i] * (d["beta"][i] + d["gamma"][i] / d["eps"][i]) + 1.0)


def _smcbs_ok(K, beta, R):
    r = quadratic_roots(K + beta, K * beta + 1.0)
    return bool(np.all(r.real < 0) and np.all(np.abs(r) <= R))


class SMC(AbstractController):
    """``smc``: classical sliding mode on the nominal model."""

    uses_sign = True
    name = "smc"
    gains_type = SMCGains
    parameterisation = SMCParameterisation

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

    uses_sign = True
    name = "smc-bs"
    gains_type = SMCBSGains
    parameterisation = SMCBSParameterisation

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
