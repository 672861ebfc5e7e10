r"""Gain parameterisations that satisfy the pole constraint by construction.

The paper keeps the closed-loop bandwidth below half the resonance: every nominal pole
``p`` of the tuned loop must satisfy ``Re p < 0`` and ``|p| <= R`` with
``R = omega_r / 2`` (14.5 rad/s by default). A :class:`Parameterisation` maps an
unconstrained raw vector ``u`` (shape ``(2, n_raw)``, one row per axis) to gains whose
nominal poles lie in that region for *every* ``u``, so every optimiser step (gradient,
CMA-ES or random sample) is feasible and no projection or penalty is needed.

Families (nominal poles as the controllers' ``poles`` methods compute them):

- ``smc-bs``: the linear part of the error dynamics has the poles of
  ``s^2 + (K + beta) s + (K beta + 1)``. Both roots lie in the disk of radius ``R`` iff
  ``b = K beta + 1 <= R^2`` and ``a = K + beta <= R + b / R``; with ``K, beta > 0`` the
  coefficients are positive, so ``Re p < 0``. The raw pair ``(u_r, u_a)`` gives the
  split ``r = K / a`` in (0, 1) and ``a`` in ``(0, a_max(r)]``, where ``a_max(r)`` is
  the largest sum the disk allows at that split (closed form below). ``gamma`` is
  ``gamma_max * sigmoid(u_g)``.
- ``smc``: poles ``-lam`` and ``-k``; each is ``R * sigmoid(.)``; ``eta`` like ``gamma``.
- ``ctc``: ``s^3 + kd s^2 + kp s + ki = (s + p)(s^2 + a s + b)`` with ``p = R sigmoid``,
  ``b = (R sigmoid)^2`` and ``a = (R + b / R) sigmoid``: every real or complex pole set
  in the half disk is reachable.
- ``pid-joint`` / ``pid-op``: the same cubic scaled by the effective mass, but the
  nominal poles depend on the start pose (``m_eq`` varies over the workspace). The cubic
  is built at the lightest effective mass of the scenario set (there the poles are
  fastest: a lighter mass moves the real pole out along the root locus; from y = 0.06
  to 0.025 m the joint-space mass grows by 27 %, and a triple pole at 7.25 rad/s for the
  heavier mass becomes a pole at 18 rad/s for the lighter); if at another start pose a
  pole leaves the region the gains are pulled towards a centre point feasible at every
  pose (a bisection on the segment, 24 halvings, keeping only points that were checked
  feasible at every pose). The result is feasible at every start pose of the set.

``strict`` (``smc-bs`` and ``smc``): the smoothed switching term ``gamma tanh(S/eps)`` has
the linear gain ``gamma / eps`` near ``S = 0`` (for ``sat`` the same), which adds to
``beta`` (resp. ``k``). The strict parameterisation constrains the poles with
``beta_eff = beta + gamma / eps`` (resp. ``k_eff = k + eta / eps``) and splits the
effective gain with a fraction ``f = sigmoid(u_f)``: ``gamma = f beta_eff eps``. Both
pole definitions then hold: the linear part has ``beta < beta_eff`` (and ``K <= R``),
which keeps its roots in the disk too.

``eps`` (the tanh width, m/s) is fixed by default (:data:`DEFAULT_EPS`, the library's
0.05 m/s) and enters as an argument; with ``tune_eps`` it is ``eps_floor + softplus(u)``,
above a floor (:data:`DEFAULT_EPS_FLOOR`) that keeps the boundary layer's slope, and the
stiffness of the ODE, finite.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers import CTCGains, PIDGains, SMCBSGains, SMCGains
from ..controllers._smc import DEFAULT_EPS
from .._errors import ConfigError

DEFAULT_SWITCHING_MAX = 200.0  # m/s^2: upper bound of gamma / eta (8.5 x the 23.4 payload demand)
DEFAULT_EPS_FLOOR = 0.01  # m/s: the smallest tunable tanh width
_DELTA = 1e-3  # keeps every pole strictly inside the left half plane
_SHRINK = 1.0 - 1e-4  # |p| <= R(1 - 1e-4): a margin over the round-off of computed (multiple) roots
_BISECT = 24


def _unit(u):
    """(delta, 1): a sigmoid kept away from 0 so that poles stay off the imaginary axis."""
    return _DELTA + (1.0 - _DELTA) * jax.nn.sigmoid(u)


def _unit_inv(v):
    v = np.clip((np.asarray(v, dtype=float) - _DELTA) / (1.0 - _DELTA), 1e-12, 1 - 1e-12)
    return np.log(v) - np.log1p(-v)


def _sig_inv(v):
    v = np.clip(np.asarray(v, dtype=float), 1e-12, 1 - 1e-12)
    return np.log(v) - np.log1p(-v)


def _softplus_inv(v):
    v = np.maximum(np.asarray(v, dtype=float), 1e-12)
    return v + np.log(-np.expm1(-v))


def quad_sum_max(r, R):
    """Largest ``a = K + beta`` with ``K = r a`` whose quadratic has both roots in |s| <= R.

    Constraints: ``b = 1 + q a^2 <= R^2`` (q = r(1 - r)) and ``q a^2 - R a + R^2 + 1 >= 0``
    (``a <= R + b/R``); the feasible set in ``a`` is ``(0, min(a_1, a_b)]`` with ``a_1``
    the smaller root of the second and ``a_b = sqrt((R^2 - 1)/q)``.
    """
    q = r * (1.0 - r)
    disc = R * R - 4.0 * q * (R * R + 1.0)
    # the square root of a safe argument: with sqrt(max(disc, 0)) reverse mode sends a zero
    # cotangent through sqrt'(0) = inf on the unselected branch and makes the gradient NaN
    real = disc > 0.0
    a1 = 2.0 * (R * R + 1.0) / (R + jnp.sqrt(jnp.where(real, disc, 1.0)))
    a1 = jnp.where(real, a1, jnp.inf)
    ab = jnp.sqrt((R * R - 1.0) / q)
    return jnp.minimum(a1, ab)


def _cubic(u, R):
    """Coefficients (c2, c1, c0) of (s + p)(s^2 + a s + b), every root in the half disk."""
    p = R * _unit(u[..., 0])
    w = R * _unit(u[..., 1])
    b = w * w
    a = (R + b / R) * _unit(u[..., 2])
    return p + a, p * a + b, p * b


def _cubic_inv(c2, c1, c0, R):
    """Raw parameters of a cubic s^3 + c2 s^2 + c1 s + c0 (its roots must be feasible)."""
    roots = np.roots([1.0, c2, c1, c0])
    # the real pole: the root with the smallest imaginary part (a real cubic has one)
    j = int(np.argmin(np.abs(roots.imag)))
    p = -float(roots[j].real)
    rest = [z for i, z in enumerate(roots) if i != j]
    a = float(-(rest[0] + rest[1]).real)
    b = float((rest[0] * rest[1]).real)
    return np.array([_unit_inv(p / R), _unit_inv(np.sqrt(b) / R), _unit_inv(a / (R + b / R))])


def quadratic_roots(a, b):
    """Roots of s^2 + a s + b (numpy, complex)."""
    return np.roots([1.0, float(a), float(b)])


@dataclasses.dataclass(frozen=True)
class Parameterisation:
    """Raw ``u`` (2, n_raw) -> gains with every nominal pole in {Re p < 0, |p| <= radius}.

    ``controller`` is the controller object (for its model and effective masses),
    ``radius`` the pole bound R (rad/s), ``strict`` also counts the switching term's
    linear gain, ``tune_eps`` adds a raw column for the tanh width above ``eps_floor``,
    ``switching_max`` bounds gamma / eta in the default (non-strict) mode, and
    ``poses`` are the start poses at which pose-dependent families (PID) must be feasible.
    """

    name: str
    controller: object
    radius: float
    strict: bool = False
    tune_eps: bool = False
    eps_floor: float = DEFAULT_EPS_FLOOR
    switching_max: float = DEFAULT_SWITCHING_MAX
    poses: tuple = ()

    def __post_init__(self):
        if self.name not in FAMILIES:
            raise ConfigError(f"no tuning parameterisation for controller {self.name!r}; "
                              f"allowed: {', '.join(FAMILIES)}")
        if not (np.isfinite(self.radius) and self.radius > 1.0):
            raise ConfigError(f"pole bound {self.radius} rad/s must be finite and > 1 "
                              "(smc-bs needs K beta + 1 <= R^2)")
        if not self.eps_floor > 0:
            raise ConfigError(f"eps floor {self.eps_floor} m/s must be > 0")
        if self.name.startswith("pid") and not self.poses:
            raise ConfigError("the PID parameterisation needs the scenario start poses")
        if self.name.startswith("pid"):
            # computed once, outside any trace (inside jit every jnp op is staged)
            with jax.ensure_compile_time_eval():
                ms = np.stack([np.asarray(self.controller.effective_mass(jnp.asarray(P, dtype=float)))
                               for P in self.poses])
                ms = np.sort(ms, axis=0)  # per axis, lightest first
                object.__setattr__(self, "_ms", ms)
                object.__setattr__(self, "_centre_g", self._make_centre())

    # ------------------------------------------------------------------ shape
    @property
    def has_switching(self) -> bool:
        return self.name in ("smc", "smc-bs")

    @property
    def columns(self) -> tuple[str, ...]:
        base = {"smc-bs": ("r", "a", "gamma"), "smc": ("lam", "k", "eta"),
                "ctc": ("p", "w", "a"), "pid-joint": ("p", "w", "a"), "pid-op": ("p", "w", "a")}[self.name]
        if self.strict and self.has_switching:
            base = base[:2] + ("f",)  # the switching gain follows from f, beta_eff and eps
        if self.tune_eps and self.has_switching:
            base = base + ("eps",)
        return base

    @property
    def n_raw(self) -> int:
        return len(self.columns)

    @property
    def size(self) -> int:
        return 2 * self.n_raw

    # ------------------------------------------------------------------ masses (PID)
    def start_gains(self, omega: float):
        """Pole placement at ``omega`` (PID: a triple pole for each axis' lightest mass)."""
        if not self.name.startswith("pid"):
            raise ConfigError("start_gains is for the PID families")
        m = jnp.asarray(self._ms[0])
        return PIDGains(gp=3.0 * omega**2 * m, gd=3.0 * omega * m, gi=omega**3 * m)

    def _masses(self):
        """Per-axis effective masses over the start poses, shape (n_poses, 2), each column
        sorted lightest first (the rows are not poses)."""
        return self._ms

    # ------------------------------------------------------------------ forward map
    def _eps(self, u, eps):
        if self.tune_eps:
            return self.eps_floor + jax.nn.softplus(u[:, self.columns.index("eps")])
        eps = DEFAULT_EPS if eps is None else eps
        return jnp.broadcast_to(jnp.asarray(eps, dtype=float), (2,))

    def gains(self, u, eps=None):
        """Gains for raw ``u`` (jit-able, differentiable). ``eps``: the fixed tanh width."""
        u = jnp.asarray(u, dtype=float).reshape(2, self.n_raw)
        R = self.radius * _SHRINK
        n = self.name
        if n == "smc-bs":
            e = self._eps(u, eps)
            r = _DELTA + (1.0 - 2.0 * _DELTA) * jax.nn.sigmoid(u[:, 0])
            a = quad_sum_max(r, R) * _unit(u[:, 1])
            K, beta_lin = r * a, (1.0 - r) * a
            if self.strict:
                # (K, beta_eff) in the disk; K <= R as well (it can exceed R by up to 1/R when
                # beta_eff is small), so that the linear part (K, beta < beta_eff) stays in it too
                K = jnp.minimum(K, R)
                f = (1.0 - _DELTA) * jax.nn.sigmoid(u[:, 2])  # keeps the linear gain > 0
                return SMCBSGains(k=K, beta=(1.0 - f) * beta_lin, gamma=f * beta_lin * e, eps=e)
            return SMCBSGains(k=K, beta=beta_lin, gamma=self.switching_max * jax.nn.sigmoid(u[:, 2]), eps=e)
        if n == "smc":
            e = self._eps(u, eps)
            lam, k = R * _unit(u[:, 0]), R * _unit(u[:, 1])
            if self.strict:
                f = (1.0 - _DELTA) * jax.nn.sigmoid(u[:, 2])  # keeps the linear gain > 0
                return SMCGains(lam=lam, k=(1.0 - f) * k, eta=f * k * e, eps=e)
            return SMCGains(lam=lam, k=k, eta=self.switching_max * jax.nn.sigmoid(u[:, 2]), eps=e)
        c2, c1, c0 = _cubic(u, R)
        if n == "ctc":
            return CTCGains(kp=c1, kd=c2, ki=c0)
        # PID: the cubic at the lightest mass, retracted towards a centre feasible everywhere.
        ms = jnp.asarray(self._masses())
        m0 = ms[0]
        raw = jnp.stack([c1 * m0, c2 * m0, c0 * m0])  # gp, gd, gi
        centre = jnp.asarray(self._centre_g)
        t = self._retract(jax.lax.stop_gradient(raw), centre, ms)
        g = centre + t * (raw - centre)
        return PIDGains(gp=g[0], gd=g[1], gi=g[2])

    def _make_centre(self):
        """PID gains feasible at every mass of the set, the retraction's anchor: a real
        triple pole at R/2 for the lightest mass if that is feasible, else slower."""
        ms = self._ms
        m = ms[0]
        # poles (s + w)^2 (s + r w): r = 1 is the triple pole; a slower integral pole (small r)
        # keeps the cubic Hurwitz for masses up to (2 + r)(1 + 2r)/r times the lightest
        for r in (1.0, 0.3, 0.1, 0.03):
            for frac in (0.5, 0.35, 0.25, 0.15, 0.1, 0.05):
                w = frac * self.radius
                c2, c1, c0 = (2 + r) * w, (1 + 2 * r) * w * w, r * w ** 3
                centre = np.stack([c1 * m, c2 * m, c0 * m])
                if np.all(_pid_feasible_np(centre, ms, self.radius)):
                    return centre
        raise ConfigError("no feasible PID centre point: the effective masses over the scenario "
                          "start poses vary too much for one gain set")

    def _retract(self, raw, centre, ms):
        """Per axis, the largest t in [0, 1] (of a bisection) with centre + t (raw - centre)
        feasible at every mass; 1 when raw itself is feasible."""
        R = self.radius

        def ok(t):
            g = centre + t * (raw - centre)
            return _pid_feasible(g, ms, R)

        def body(_, lohi):
            lo, hi = lohi
            mid = 0.5 * (lo + hi)
            good = ok(mid)
            return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

        full = ok(jnp.ones(2))
        lo, hi = jax.lax.fori_loop(0, _BISECT, body, (jnp.zeros(2), jnp.ones(2)))
        return jnp.where(full, 1.0, lo)

    # ------------------------------------------------------------------ inverse map
    def raw_from_gains(self, gains) -> np.ndarray:
        """Raw parameters reproducing ``gains`` (they must be feasible; strict: see below).

        In strict mode gains whose switching gain breaks the bound (the pole-placement
        defaults, gamma / eps = 800 1/s) are first made feasible: the linear poles are
        kept (beta_eff = beta) and half of beta_eff goes to the switching term.
        """
        R = self.radius * _SHRINK
        n = self.name
        d = {k: np.asarray(v, dtype=float) for k, v in gains.as_dict().items()}
        rows = []
        for i in range(2):
            if n == "smc-bs":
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
                row = [_sig_inv((r - _DELTA) / (1 - 2 * _DELTA)), _unit_inv(min(a / amax, 1.0))]
                row += [_sig_inv(f / (1 - _DELTA))] if self.strict else [_sig_inv(gamma / self.switching_max)]
            elif n == "smc":
                lam, k, eta, e = d["lam"][i], d["k"][i], d["eta"][i], d["eps"][i]
                keff = k + eta / e if self.strict else k
                if self.strict and keff > R:
                    keff, f = k, 0.5
                else:
                    f = (eta / e) / keff if keff > 0 else 0.5
                row = [_unit_inv(lam / R), _unit_inv(min(keff / R, 1.0))]
                row += [_sig_inv(f / (1 - _DELTA))] if self.strict else [_sig_inv(eta / self.switching_max)]
            elif n == "ctc":
                row = list(_cubic_inv(d["kd"][i], d["kp"][i], d["ki"][i], R))
            else:
                m0 = self._masses()[0][i]
                row = list(_cubic_inv(d["gd"][i] / m0, d["gp"][i] / m0, d["gi"][i] / m0, R))
            if self.tune_eps and self.has_switching:
                row.append(float(_softplus_inv(max(d["eps"][i] - self.eps_floor, 1e-6))))
            rows.append(row)
        return np.asarray(rows, dtype=float)

    # ------------------------------------------------------------------ poles
    def poles(self, gains, strict: bool | None = None) -> dict:
        """Nominal poles ``{label: array [axis, pole]}``; ``strict`` counts gamma/eps (eta/eps).

        PID families report one entry per distinct start pose; the others one entry.
        """
        strict = self.strict if strict is None else strict
        ctrl = self.controller
        if self.name.startswith("pid"):
            out = {}
            for P in self.poses:
                out[f"start ({P[0]:g}, {P[1]:g})"] = np.asarray(ctrl.poles(gains, jnp.asarray(P)))
            return out
        if strict and self.name == "smc-bs":
            d = gains.as_dict()
            rows = [quadratic_roots(d["k"][i] + d["beta"][i] + d["gamma"][i] / d["eps"][i],
                                    d["k"][i] * (d["beta"][i] + d["gamma"][i] / d["eps"][i]) + 1.0)
                    for i in range(2)]
            return {"nominal": np.stack(rows)}
        if strict and self.name == "smc":
            d = gains.as_dict()
            rows = [np.array([-d["lam"][i], -(d["k"][i] + d["eta"][i] / d["eps"][i])], dtype=complex)
                    for i in range(2)]
            return {"nominal": np.stack(rows)}
        return {"nominal": np.asarray(ctrl.poles(gains, jnp.asarray(self.poses[0] if self.poses else (0.0, 0.04))))}

    def feasible(self, gains, strict: bool | None = None, tol: float = 1e-7) -> bool:
        """Every nominal pole has Re p < 0 and |p| <= radius (1 + tol)."""
        for P in self.poles(gains, strict).values():
            P = np.asarray(P)
            if not (np.all(P.real < 0) and np.all(np.abs(P) <= self.radius * (1 + tol))):
                return False
        return True


def _smcbs_ok(K, beta, R):
    r = quadratic_roots(K + beta, K * beta + 1.0)
    return bool(np.all(r.real < 0) and np.all(np.abs(r) <= R))


def _companion_roots(c):
    """Roots of m s^3 + c2 s^2 + c1 s + c0 per axis; c = (m, c2, c1, c0), each (2,)."""
    m, c2, c1, c0 = c
    z = jnp.zeros_like(m)
    o = jnp.ones_like(m)
    A = jnp.stack([jnp.stack([-c2 / m, -c1 / m, -c0 / m], -1),
                   jnp.stack([o, z, z], -1),
                   jnp.stack([z, o, z], -1)], -2)
    return jnp.linalg.eigvals(A)


def _pid_feasible(g, ms, R):
    """Per axis: the cubic m s^3 + gd s^2 + gp s + gi feasible at every mass row of ms."""
    gp, gd, gi = g[0], g[1], g[2]
    ok = jnp.ones(2, dtype=bool)
    for j in range(ms.shape[0]):
        roots = _companion_roots((ms[j], gd, gp, gi))
        ok = ok & jnp.all(roots.real < 0, axis=-1) & jnp.all(jnp.abs(roots) <= R, axis=-1)
        # Hurwitz check in closed form too (eigvals round-off near the imaginary axis)
        ok = ok & (gd > 0) & (gp > 0) & (gi > 0) & (gd * gp > ms[j] * gi)
    return ok


def _pid_feasible_np(g, ms, R):
    return np.asarray(_pid_feasible(jnp.asarray(g), jnp.asarray(ms), R))


FAMILIES = ("smc-bs", "smc", "ctc", "pid-joint", "pid-op")
