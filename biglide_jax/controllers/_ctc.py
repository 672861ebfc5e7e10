r"""Computed torque control (eqs. 34-36).

:math:`\Gamma = M(\hat P)\lambda + N(\hat P, \dot{\hat P})`,
:math:`\lambda = \ddot P_d + k_d \dot e + k_p e + k_i \int e`, :math:`e = P_d - \hat P`.
The nominal error dynamics :math:`\dddot{\,\int e} \ldots` have the characteristic
polynomial :math:`s^3 + k_d s^2 + k_p s + k_i`: :math:`k_p = 3\omega^2`,
:math:`k_d = 3\omega`, :math:`k_i = \omega^3` put a triple pole at :math:`-\omega`.

Tuning parameterisation (:class:`CTCParameterisation`): ``s^3 + kd s^2 + kp s + ki =
(s + p)(s^2 + a s + b)``, the cubic of :func:`._constraint.cubic`, so every real or
complex pole set in the half disk is reachable.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._rows import each
from ._base import AbstractController, Gains, computed_force
from ._constraint import AbstractParameterisation, cubic, cubic_inv


class CTCGains(Gains):
    KEYS = ("kp", "kd", "ki")
    kp: jnp.ndarray
    kd: jnp.ndarray
    ki: jnp.ndarray


class CTCParameterisation(AbstractParameterisation):
    """``ctc``: the error dynamics' cubic from a real pole ``p`` and a pair (``w``, ``a``)."""

    base_columns = ("p", "w", "a")

    def _gains(self, u, R, eps):
        c2, c1, c0 = cubic(u, R)
        return CTCGains(kp=c1, kd=c2, ki=c0)

    def _raw_row(self, d, i, R):
        return list(cubic_inv(d["kd"][i], d["kp"][i], d["ki"][i], R))


class CTC(AbstractController):
    """``ctc``: feedback linearisation with the nominal model and a PID outer loop."""

    name = "ctc"
    gains_type = CTCGains
    parameterisation = CTCParameterisation
    n_state = 2

    def law(self, k, meas, ref, state):
        g = k["g"]
        e = each(lambda r, m: r - m, ref.P, meas.P)
        de = each(lambda r, m: r - m, ref.dP, meas.dP)
        lam = each(lambda dd, kd, de_, kp, e_, ki, c: dd + kd * de_ + kp * e_ + ki * c,
                   ref.ddP, g["kd"], de, g["kp"], e, g["ki"], state)
        return computed_force(k["L"], meas, lam), e

    def default_gains(self, omega, P0):
        one = jnp.ones(2)
        return CTCGains(kp=3.0 * omega**2 * one, kd=3.0 * omega * one, ki=omega**3 * one)

    def poles(self, gains, P0):
        return np.stack([np.roots([1.0, float(gains.kd[i]), float(gains.kp[i]), float(gains.ki[i])])
                         for i in range(2)])
