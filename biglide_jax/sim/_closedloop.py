r"""The closed loop: plant, controller and reference in one vector field, solved by diffrax.

The state is ``(plant state, controller state, cost)`` where the cost accumulators
integrate the paper's criteria (eqs. 37-38) as extra ODE states:

.. math::

    \mathrm{IAE}_i = \int_0^T |P_{d,i} - P_i|\,dt, \qquad
    \mathrm{ISV}_i = \int_0^T \Gamma_i^2\,dt,

with the *true* end effector :math:`P`. The controller runs continuously inside the
vector field (as the paper's Simulink model) or, with ``sample_rate``, as a sampled
controller with zero-order hold (one diffrax solve per sample interval, the controller
state advanced by forward Euler at the sample instants).

Failure (MODEL.md): a terminating event stops the solve when the end effector leaves the
workspace, an actuator its stroke, or the state stops being finite; a solver that gives
up (too many steps) is flagged too; so is an ``equilibrium`` start for which no rest
state exists. Each is a bit of ``Rollout.failure``; a failed rollout keeps the
criteria accumulated until it stopped (``iae``, ``isv``) and reports ``stable = False``.
Everything is elementwise, so under ``vmap`` a failing member never changes the others.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..controllers import AbstractController
from .._errors import ConfigError
from ..model._kinematics import FLAG_HIGH, FLAG_LOW, FLAG_STROKE
from ..plants import AbstractPlant
from ..plants._base import FLAG_NONFINITE
from ..trajectories._trajectories import AbstractTrajectory, Hold, RefSample

FLAG_SOLVER = 16
FLAG_NO_EQUILIBRIUM = 32

FAILURE_REASONS = {
    FLAG_LOW: "low_singularity",
    FLAG_HIGH: "high_singularity",
    FLAG_STROKE: "stroke",
    FLAG_NONFINITE: "nonfinite",
    FLAG_SOLVER: "solver",
    FLAG_NO_EQUILIBRIUM: "no_equilibrium",
}
FAILURE_TEXT = {
    "low_singularity": "the end effector reached the low-singularity margin (y <= y_min)",
    "high_singularity": "the end effector reached the high-singularity margin (y >= a - y_margin)",
    "stroke": "an actuator left its stroke (|q_a| > stroke)",
    "nonfinite": "the state stopped being finite",
    "solver": "the solver gave up (too many steps or step size too small)",
    "no_equilibrium": "no closed-loop rest state holding the start pose exists in the workspace",
}

STARTS = ("equilibrium", "rest")
SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "heun": diffrax.Heun,
    "rk4": None,  # classic fixed-step RK4, built below
}


def failure_reason(code) -> str:
    """The failure code as a ``+``-joined list of reasons ("" when stable)."""
    code = int(code)
    return "+".join(name for bit, name in FAILURE_REASONS.items() if code & bit)


_RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


def _linear_interpolation(*, t0, t1, y0, y1, k=None):
    del k  # the stages of RK4 give no cheap dense output: interpolate linearly
    return diffrax.LocalLinearInterpolation(t0=t0, t1=t1, y0=y0, y1=y1)


class _RK4(diffrax.AbstractERK):
    """Classic fourth-order Runge-Kutta (fixed step only)."""

    tableau: ClassVar[diffrax.ButcherTableau] = _RK4_TABLEAU
    interpolation_cls: ClassVar = staticmethod(_linear_interpolation)

    def order(self, terms):
        return 4


def _rk4():
    return _RK4()


class SolverConfig(eqx.Module):
    """How the closed loop is integrated. ``dt`` set: fixed steps; otherwise adaptive.

    The defaults (Tsit5, rtol 1e-7, atol 1e-10) keep the criteria converged to well
    under 0.1 % (``tests/test_closedloop.py`` halves them and checks).
    """

    solver: str = eqx.field(static=True, default="tsit5")
    rtol: float = eqx.field(static=True, default=1e-7)
    atol: float = eqx.field(static=True, default=1e-10)
    dt: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=20000)
    adjoint: str = eqx.field(static=True, default="reverse")

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise ConfigError(f"unknown solver {self.solver!r}; allowed: {', '.join(SOLVERS)}")
        if self.adjoint not in ("reverse", "forward"):
            raise ConfigError(f"unknown adjoint {self.adjoint!r}; allowed: reverse, forward")
        if self.solver in ("rk4", "heun") and self.dt is None:
            raise ConfigError(f"solver {self.solver!r} needs a fixed step dt")
        if self.dt is not None and not self.dt > 0:
            raise ConfigError(f"fixed step dt = {self.dt} must be > 0")

    def make_solver(self):
        return _rk4() if self.solver == "rk4" else SOLVERS[self.solver]()

    def controller(self):
        if self.dt is not None:
            return diffrax.ConstantStepSize()
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)

    def make_adjoint(self):
        return diffrax.ForwardMode() if self.adjoint == "forward" else diffrax.RecursiveCheckpointAdjoint()


class Rollout(eqx.Module):
    """One closed-loop run. Arrays gain a leading axis per ``vmap``.

    ``iae`` (m s) and ``isv`` (N^2 s) are accumulated until ``t_end`` (the horizon, or
    the failure time); ``failure`` is 0 for a stable run, else bits of
    :data:`FAILURE_REASONS`. Time series (``ts``, ``P``, ``P_ref``, ``force``) are present
    when requested; entries after a failure are ``inf``.
    """

    iae: jnp.ndarray
    isv: jnp.ndarray
    failure: jnp.ndarray
    t_end: jnp.ndarray
    state0: jnp.ndarray
    final_state: jnp.ndarray
    ts: jnp.ndarray | None = None
    P: jnp.ndarray | None = None
    P_ref: jnp.ndarray | None = None
    force: jnp.ndarray | None = None

    @property
    def stable(self):
        return self.failure == 0


class ClosedLoop(eqx.Module):
    plant: AbstractPlant
    controller: AbstractController
    gains: eqx.Module
    trajectory: AbstractTrajectory

    def outputs(self, t, x, c):
        ref = self.trajectory(t)
        F, dc = self.controller.force(self.gains, self.plant.measure_at(t, x), ref, c)
        return ref, F, dc

    def vector_field(self, t, y, _):
        x, c, _cost = y
        ref, F, dc = self.outputs(t, x, c)
        err = ref.P - self.plant.end_effector(x)
        return self.plant.vector_field(x, F), dc, jnp.concatenate([jnp.abs(err), F * F])

    def held_vector_field(self, t, y, F):
        """The plant under a held force (sampled control); cost as in ``vector_field``."""
        x, _cost = y
        err = self.trajectory(t).P - self.plant.end_effector(x)
        return self.plant.vector_field(x, F), jnp.concatenate([jnp.abs(err), F * F])


def equilibrium_state(plant, controller, gains, P0, *, max_steps: int = 100):
    """The closed loop at rest with the reference frozen at ``P0`` (MODEL.md).

    A Newton root solve (optimistix, implicit gradients) on the accelerations and the
    controller-state rates, with all velocities zero, started from the plant's own rest
    state. Returns ``(plant state, controller state, failure flag)``.
    """
    rplant = plant.for_root_solve()
    rctrl = controller.for_root_solve()
    P0 = jnp.asarray(P0, dtype=float)
    ref = RefSample(P0, jnp.zeros(2), jnp.zeros(2))
    n = rplant.n_pos
    x0 = rplant.rest_state(P0)
    z0 = jnp.concatenate([x0[:n], rctrl.init_state()])

    def residual(z, _):
        x = jnp.concatenate([z[:n], jnp.zeros(n)])
        F, dc = rctrl.force(gains, rplant.measure(x), ref, z[n:])
        return jnp.concatenate([rplant.vector_field(x, F)[n:], dc])

    solver = optx.Newton(rtol=1e-11, atol=1e-13)
    sol = optx.root_find(residual, solver, z0, max_steps=max_steps, throw=False)
    z = sol.value
    x = jnp.concatenate([z[:n], jnp.zeros(n)])
    res = residual(z, None)
    # Judged by the residual, not by Newton's own stopping test: with a steep boundary
    # layer (eps <= 3e-3) rounding keeps |f| above Newton's atol at a root it has found.
    ok = jnp.all(jnp.isfinite(z)) & (jnp.max(jnp.abs(res)) < 1e-6) & (plant.failure_flags(x) == 0)
    flag = jnp.where(ok, 0, FLAG_NO_EQUILIBRIUM).astype(jnp.int32)
    # A failed solve still starts from a finite state, so the batch carries on cleanly.
    x = jnp.where(ok, x, plant.rest_state(P0))
    c = jnp.where(ok, z[n:], controller.init_state())
    return x, c, flag


def initial_state(plant, controller, gains, P0, start: str):
    if start == "rest":
        return plant.rest_state(P0), controller.init_state(), jnp.int32(0)
    if start == "equilibrium":
        return equilibrium_state(plant, controller, gains, P0)
    raise ConfigError(f"unknown start {start!r}; allowed: {', '.join(STARTS)}")


def _event(plant):
    def cond_fn(t, y, args, **kwargs):
        return plant.failure_flags(y[0]) != 0

    return diffrax.Event(cond_fn)


def _solve(term, y0, t0, t1, args, cfg: SolverConfig, event, saveat):
    dt0 = cfg.dt if cfg.dt is not None else 1e-3
    return diffrax.diffeqsolve(
        term, cfg.make_solver(), t0, t1, dt0, y0, args=args, saveat=saveat,
        stepsize_controller=cfg.controller(), adjoint=cfg.make_adjoint(), event=event,
        max_steps=cfg.max_steps, throw=False,
    )


def _solver_flag(result):
    bad = (result != diffrax.RESULTS.successful) & (result != diffrax.RESULTS.event_occurred)
    return jnp.where(bad, FLAG_SOLVER, 0).astype(jnp.int32)


def rollout(plant: AbstractPlant, controller: AbstractController, gains, trajectory: AbstractTrajectory,
            *, start: str = "equilibrium", sample_rate: float | None = None,
            solver: SolverConfig = SolverConfig(), n_save: int = 0) -> Rollout:
    """Simulate one closed loop over ``[0, trajectory.horizon]`` (pure: jit, vmap and grad it).

    ``n_save`` > 0 also records ``n_save`` evenly spaced samples of the true pose, the
    reference and the forces (continuous mode; in sampled mode the sample instants).
    """
    loop = ClosedLoop(plant, controller, gains, trajectory)
    x0, c0, flag0 = initial_state(plant, controller, gains, trajectory.start, start)
    T = trajectory.horizon
    if sample_rate is None:
        return _continuous(loop, x0, c0, flag0, T, solver, n_save)
    return _sampled(loop, x0, c0, flag0, T, float(sample_rate), solver, n_save)


def _continuous(loop, x0, c0, flag0, T, cfg, n_save):
    term = diffrax.ODETerm(loop.vector_field)
    y0 = (x0, c0, jnp.zeros(4))
    if n_save > 0:
        def save_fn(t, y, args):
            ref, F, _ = loop.outputs(t, y[0], y[1])
            return loop.plant.end_effector(y[0]), ref.P, F, y

        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(t1=True),
                                      diffrax.SubSaveAt(ts=jnp.linspace(0.0, T, n_save), fn=save_fn)])
    else:
        saveat = diffrax.SaveAt(t1=True)
    sol = _solve(term, y0, 0.0, T, None, cfg, _event(loop.plant), saveat)
    final = sol.ys[0] if n_save > 0 else sol.ys
    xT, _, cost = (leaf[-1] for leaf in final)
    t_end = (sol.ts[0] if n_save > 0 else sol.ts)[-1]
    flags = flag0 | loop.plant.failure_flags(xT) | _solver_flag(sol.result)
    extra = {}
    if n_save > 0:
        P, P_ref, F, _ = sol.ys[1]
        extra = dict(ts=sol.ts[1], P=P, P_ref=P_ref, force=F)
    return Rollout(iae=cost[:2], isv=cost[2:], failure=flags, t_end=t_end, state0=x0,
                   final_state=xT, **extra)


def _sampled(loop, x0, c0, flag0, T, rate, cfg, n_save):
    n = int(round(T * rate))
    if n < 1:
        raise ConfigError(f"sample rate {rate} Hz gives no sample over the horizon {T} s")
    h = T / n
    term = diffrax.ODETerm(loop.held_vector_field)
    event = _event(loop.plant)

    def step(carry, k):
        x, c, cost, flags, t_end = carry
        t0 = k * h
        ref, F, dc = loop.outputs(t0, x, c)
        sol = _solve(term, (x, cost), t0, t0 + h, F, cfg, event, diffrax.SaveAt(t1=True))
        x1, cost1 = (leaf[-1] for leaf in sol.ys)
        new = loop.plant.failure_flags(x1) | _solver_flag(sol.result)
        alive = flags == 0
        keep = lambda a, b: jnp.where(alive, a, b)
        carry = (keep(x1, x), keep(c + h * dc, c), keep(cost1, cost), keep(new, flags),
                 keep(sol.ts[-1], t_end))
        samples = (t0, loop.plant.end_effector(x), ref.P, F)
        return carry, tuple(jnp.where(alive, v, jnp.inf) for v in samples)

    init = (x0, c0, jnp.zeros(4), flag0, jnp.asarray(0.0))
    (xT, _, cost, flags, t_end), (ts, P, P_ref, F) = jax.lax.scan(step, init, jnp.arange(n))
    extra = dict(ts=ts, P=P, P_ref=P_ref, force=F) if n_save > 0 else {}
    return Rollout(iae=cost[:2], isv=cost[2:], failure=flags, t_end=t_end, state0=x0,
                   final_state=xT, **extra)


def linearised_eigenvalues(plant, controller, gains, P0):
    """Eigenvalues of the closed loop linearised at its rest state holding ``P0``.

    A positive real part means the loop is unstable there however small the motion: this
    is how the report explains a divergence (for example the joint resonance).
    Returns ``(eigenvalues, equilibrium failure flag)``.
    """
    x, c, flag = equilibrium_state(plant, controller, gains, P0)
    loop = ClosedLoop(plant.for_root_solve(), controller.for_root_solve(), gains, Hold(P0))
    n = x.shape[0]

    def field(z):
        dx, dc, _ = loop.vector_field(0.0, (z[:n], z[n:], jnp.zeros(4)), None)
        return jnp.concatenate([dx, dc])

    A = jax.jacfwd(field)(jnp.concatenate([x, c]))
    return jnp.linalg.eigvals(A), flag
