r"""The closed loop: plant, controller and reference in one vector field, solved by diffrax.

:class:`ClosedLoop` composes the one closed-loop field from the plant's, the
controller's and the reference's row methods and the criteria: the same field that the
fixed-step batch driver (:mod:`._fixedstep`) integrates for a whole batch.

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

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.flatten_util import ravel_pytree

from .._errors import ConfigError
from .._failure import (
    FAILURE_REASONS, FAILURE_TEXT, FLAG_NO_EQUILIBRIUM, FLAG_SOLVER, failure_reason,
)
from .._rows import computed_once, rows, stack_rows
from ..controllers import AbstractController
from ..plants import AbstractPlant
from ..trajectories import AbstractTrajectory, Hold, RefSample
from ._crossing import bisect_crossing, hermite, rk4_tableau, step_back
from ._jit import QUICK_COMPILE, filter_jit, traced_once
from ._solver import SOLVERS, SolverConfig

__all__ = [
    "FAILURE_REASONS", "FAILURE_TEXT", "SOLVERS", "STARTS", "ClosedLoop", "Rollout",
    "SolverConfig", "criteria_rates", "equilibrium_state", "failure_reason", "initial_state",
    "linearised_eigenvalues", "rollout",
]

STARTS = ("equilibrium", "rest")
LAYOUTS = ("arrays", "rows")


def criteria_rates(P_ref, P, force):
    """The integrands of the paper's criteria (eqs. 37-38): ``|P_d - P|`` with the *true*
    pose, and ``Gamma^2``, as four rows (IAE_x, IAE_y, ISV_1, ISV_2)."""
    return (jnp.abs(P_ref[0] - P[0]), jnp.abs(P_ref[1] - P[1]), force[0] * force[0],
            force[1] * force[1])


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
    """Plant, controller (with its gains) and reference: the closed-loop vector field.

    :meth:`prepare` computes every per-rollout constant once; :meth:`field` is the field
    on rows (``biglide_jax._rows``), the one both drivers integrate; :meth:`vector_field`
    is diffrax's term on one member's ``(plant state, controller state, criteria)``.
    """

    plant: AbstractPlant
    controller: AbstractController
    gains: eqx.Module
    trajectory: AbstractTrajectory

    def prepare(self) -> dict:
        return dict(plant=self.plant.prepare(), controller=self.controller.prepare(self.gains),
                    trajectory=self.trajectory.prepare())

    def outputs(self, k, t, x, c, *, once=False):
        """The reference, the force and the controller state's rate at ``t``, as rows.

        ``once``: each layer's output (reference, measurement, force) materialised by
        :func:`~biglide_jax._rows.computed_once`. diffrax's per-member terms ask for it:
        under ``jax.vmap`` XLA otherwise recomputes the force and the measurement inside
        every kernel that reads them (1.5x the time of a vmapped solve at 64 members).
        The batch-last driver asks for it too, since its values are computed once there as
        well (BENCHMARKS.md, log rows 50 and 84)."""
        keep = computed_once if once else (lambda v: v)
        ref = keep(self.trajectory.sample(k["trajectory"], t))
        meas = keep(self.plant.sense(k["plant"], t, x))
        F, dc = keep(self.controller.law(k["controller"], meas, ref, c))
        return ref, F, dc

    def field(self, k, t, x, c, *, once=False):
        """``(d plant state, d controller state, criteria rates)``, each a tuple of rows
        (``once``: see :meth:`outputs`)."""
        ref, F, dc = self.outputs(k, t, x, c, once=once)
        dx = self.plant.field(k["plant"], x, F)
        return dx, tuple(dc), criteria_rates(ref.P, self.plant.pose(k["plant"], x), F)

    def held_field(self, k, t, x, F, *, once=False):
        """The plant under a held force (sampled control), and the criteria rates."""
        ref = self.trajectory.sample(k["trajectory"], t)
        ref = computed_once(ref) if once else ref
        return self.plant.field(k["plant"], x, F), criteria_rates(ref.P, self.plant.pose(k["plant"], x), F)

    @traced_once
    def vector_field(self, t, y, k=None):
        """The field on one member's arrays ``y = (x, c, cost)``, ``k`` the prepared
        constants (computed here when not given)."""
        k = self.prepare() if k is None else k
        x, c, _ = y
        dx, dc, dcost = self.field(k, t, rows(x), rows(c), once=True)
        # The stacked derivative too: diffrax stores it twice per stage (the stage table and
        # the FSAL value, in two layouts), and XLA would evaluate its last terms twice.
        return computed_once((stack_rows(dx), stack_rows(dc) if dc else c, stack_rows(dcost)))

    @traced_once
    def row_vector_field(self, t, y, k):
        """diffrax's term: ``y = (x, c, cost)``, each a tuple of rows (see
        :func:`_row_state`), ``k`` the prepared constants."""
        x, c, cost = y
        dx, dc, dcost = self.field(k, t, x, c if isinstance(c, tuple) else (), once=True)
        return _like(dx, x), _like(dc, c), _like(dcost, cost)

    @traced_once
    def held_vector_field(self, t, y, args):
        """diffrax's term of a sample interval: ``y = (x, cost)`` (arrays or rows),
        ``args = (k, force)``."""
        k, F = args
        dx, dcost = self.held_field(k, t, _as_rows(y[0]), F, once=True)
        if isinstance(y[0], tuple):
            return _like(dx, y[0]), _like(dcost, y[1])
        return stack_rows(dx), stack_rows(dcost)


def _row_state(*arrays):
    """One member's state arrays as tuples of rows: diffrax's state in this driver.

    Under ``jax.vmap`` every row is then one contiguous ``(B,)`` array, as the field
    computes it. With ``(n,)`` arrays the batch would be the major axis, ``(B, n)``, and
    every field evaluation would split its state into strided columns and interleave its
    derivative back (the concatenate and transpose kernels took 40 % of a vmapped solve's
    time, XLA's profiler, batch 256)."""
    return tuple(rows(a) if a.shape[0] else a for a in arrays)


def _as_rows(part):
    """A state part as rows, whichever form diffrax carries it in."""
    return part if isinstance(part, tuple) else rows(part)


def _like(rs, ref):
    """Rows ``rs`` (any broadcastable shapes) with the shape and dtype of the rows ``ref``
    (an empty state, a ``(0,)`` array, stays itself)."""
    if not isinstance(ref, tuple):
        return ref
    return tuple(jnp.broadcast_to(jnp.asarray(r, v.dtype), v.shape) for r, v in zip(rs, ref))


# The unit (m/s^2 and the controller states' rates) of the residual the Newton solve
# below sees. optimistix stops when the step is within rtol |z| + atol and the residual
# within atol (1e-13), and the rounding of the accelerations at the root reaches
# 1.4e-13 m/s^2, so in plain units some members never passed the residual's test and
# ran all ``max_steps`` iterations, and each vmapped batch with them: 135 of 2,048
# fallback members of a sweep (all at the start (+-0.04, 0.06) m), and the start states
# of 256 such members took 21 ms, a third of a 2 ms pass. In units of 1,000 m/s^2 every
# member stops after 3-8 iterations at a root within 5e-17 of the one before (the same
# largest residual, 1.4e-13 m/s^2), 11 against 146 ms for the 2,048 (BENCHMARKS.md, log
# row 93).
_RESIDUAL_UNIT = 1e3
_NEWTON = optx.Newton(rtol=1e-11, atol=1e-13)


def rest_root(residual, z_init, max_steps: int):
    """optimistix's Newton solution of ``residual(z) = 0`` from ``z_init`` (the residual
    in units of :data:`_RESIDUAL_UNIT`: Newton's iterates do not depend on them, its
    stopping test does), not raising where it does not converge."""
    return optx.root_find(lambda z_, _: residual(z_) / _RESIDUAL_UNIT, _NEWTON, z_init,
                          max_steps=max_steps, throw=False)


def rest_problem(plant, controller, gains, P0):
    """The root problem of :func:`equilibrium_state`: ``(residual, z0)``, the residual of
    the positions and controller state ``z`` (:func:`_rest_residual` with the reference
    frozen at ``P0``) and the start of the solve, the plant's own rest state."""
    rplant = plant.for_root_solve()
    rctrl = controller.for_root_solve()
    P0 = jnp.asarray(P0, dtype=float)
    ref = RefSample(P0, jnp.zeros(2), jnp.zeros(2))
    z0 = jnp.concatenate([rplant.rest_state(P0)[:rplant.n_pos], rctrl.init_state()])
    return (lambda z: _rest_residual(rplant, rctrl, gains, ref, z)), z0


def equilibrium_state(plant, controller, gains, P0, *, max_steps: int = 100):
    """The closed loop at rest with the reference frozen at ``P0`` (MODEL.md).

    A Newton root solve (optimistix) on the accelerations and the controller-state
    rates, with all velocities zero, started from the plant's own rest state. Returns
    ``(plant state, controller state, failure flag)``.

    Its derivatives follow from the implicit function theorem, ``dz*/dθ = -(∂r/∂z)^{-1}
    ∂r/∂θ`` at the root (``jax.lax.custom_root``, a dense solve of the small Jacobian),
    not from optimistix's own implicit adjoint: that one checks its linear solve with a
    host callback, and JAX keeps no compiled program that holds one in its persistent
    cache, so every gradient program of the tuner was compiled again in every run
    (BENCHMARKS.md, log row 58).
    """
    residual, z0 = rest_problem(plant, controller, gains, P0)
    n = plant.n_pos

    def newton(f, z_init):
        return rest_root(f, z_init, max_steps).value

    z = jax.lax.custom_root(residual, z0, newton, _dense_tangent_solve)
    x = jnp.concatenate([z[:n], jnp.zeros(n)])
    res = residual(z)
    # Judged by the residual, not by Newton's own stopping test: with a steep boundary
    # layer (eps <= 3e-3) rounding keeps |f| above Newton's atol at a root it has found.
    ok = jnp.all(jnp.isfinite(z)) & (jnp.max(jnp.abs(res)) < 1e-6) & (plant.failure_flags(x) == 0)
    flag = jnp.where(ok, 0, FLAG_NO_EQUILIBRIUM).astype(jnp.int32)
    # A failed solve still starts from a finite state, so the batch carries on cleanly.
    x = jnp.where(ok, x, plant.rest_state(jnp.asarray(P0, dtype=float)))
    c = jnp.where(ok, z[n:], controller.init_state())
    return x, c, flag


@traced_once
def _rest_residual(plant, controller, gains, ref, z):
    """The accelerations and controller-state rates at the positions and controller state
    ``z`` with all velocities zero: zero at the equilibrium (:func:`equilibrium_state`)."""
    n = plant.n_pos
    x = jnp.concatenate([z[:n], jnp.zeros(n)])
    F, dc = controller.force(gains, plant.measure(x), ref, z[n:])
    return jnp.concatenate([plant.vector_field(x, F)[n:], dc])


def _dense_tangent_solve(linear, b):
    """``x`` with ``linear(x) = b``, through the dense Jacobian of ``linear``."""
    return jnp.linalg.solve(jax.jacfwd(linear)(b), b)


def initial_state(plant, controller, gains, P0, start: str):
    if start == "rest":
        return plant.rest_state(P0), controller.init_state(), jnp.int32(0)
    if start == "equilibrium":
        return equilibrium_state(plant, controller, gains, P0)
    raise ConfigError(f"unknown start {start!r}; allowed: {', '.join(STARTS)}")


# The failure time is located at the crossing of the limit, not at the end of the step
# that crossed it (at a step end the criteria until failure include the part of the step
# past the limit: 8 % of ISV in a measured case). The forward solve stops at the end of
# that step, exactly as before (so vmapped members that do not fail keep every bit); from
# there, substeps of RK4 backwards find the substep that holds the crossing, and the
# crossing is bisected on its interpolant (``_crossing.py``). A root-finding event in the
# forward solve would re-interpolate every member's final state in a batch where one
# fails; a backward diffrax solve cost half again the compilation of a rollout.
_BACK_DT = 1e-4  # s
_BACK_MAX = 1000  # substeps: the crossing is looked for up to 0.1 s back


def _plant_constants(args):
    """The plant's prepared constants from a solve's ``args``: the loop's constants ``k``
    (continuous control) or ``(k, F)`` (sampled control, the held force beside them)."""
    return (args[0] if isinstance(args, tuple) else args)["plant"]


def _event(plant):
    # A boolean event (the failure bits, as the fixed-step driver checks them) and not the
    # real-valued margin: diffrax does no root-find here either way (the crossing is
    # located afterwards, above), and under vmap the real-valued event made every step
    # about 1.4x as slow at 64 members (BENCHMARKS.md log row 50).
    def failed(t, y, args, **kwargs):
        return plant.flags(_plant_constants(args), _as_rows(y[0])) != 0

    return diffrax.Event(failed)


def _locate_back(field, margin, t1, y1, t_floor):
    """The state and time of the crossing before ``(t1, y1)`` (a state past a limit),
    found by RK4 substeps of ``_BACK_DT`` backwards; ``(y1, t1, False)`` if none is
    found within ``_BACK_MAX`` substeps or before ``t_floor``.

    The search is not differentiated (a ``while_loop``); the located state takes the
    derivative of ``y1``, the step's end, as the driver reported before locating."""
    z1, unravel = ravel_pytree(y1)
    f = lambda t, z: ravel_pytree(field(t, unravel(z)))[0]
    m = lambda z: margin(unravel(z))
    tab = rk4_tableau()
    h = jnp.asarray(_BACK_DT, z1.dtype)

    def cond(c):
        t, z, _, _, _, done, i = c
        return ~done & (i < _BACK_MAX) & (t - h >= t_floor)

    def body(c):
        t, z, _, _, _, _, i = c
        z0, f0, fz = step_back(f, tab, t, h, z)
        inside = (m(z0) > 0) & jnp.all(jnp.isfinite(z0))
        return (jnp.where(inside, t, t - h), jnp.where(inside, z, z0), z0, f0, fz, inside, i + 1)

    zeros = jnp.zeros_like(z1)
    t, z, z0, f0, fz, found, _ = jax.lax.while_loop(
        cond, body, jax.lax.stop_gradient((t1, z1, zeros, zeros, zeros, jnp.asarray(False), 0)))
    theta = bisect_crossing(m, lambda th: hermite(z0, f0, z, fz, h, th), t)
    z_at = jax.lax.stop_gradient(hermite(z0, f0, z, fz, h, theta))
    y = unravel(z1 + jnp.where(found, z_at - jax.lax.stop_gradient(z1), 0.0))
    return y, jnp.where(found, t - h + theta * h, t1), found


def _finish(plant, term, sol, args, t_floor, sub=None):
    """The final state, time and failure bits of a solve (its ``SaveAt`` sub ``sub``, when
    it has several), with a failure located at the crossing of the limit (see above)."""
    ys, ts = (sol.ys, sol.ts) if sub is None else (sol.ys[sub], sol.ts[sub])
    y1 = jax.tree.map(lambda leaf: leaf[-1], ys)
    t1 = ts[-1]
    k = _plant_constants(args)
    fired = jnp.asarray(sol.event_mask)

    def back():
        y, t, found = _locate_back(lambda t_, y_: term.vf(t_, y_, args),
                                   lambda y_: plant.margin(k, _as_rows(y_[0])),
                                   t1, y1, t_floor)
        ok = fired & found
        return jax.tree.map(lambda a, b: jnp.where(ok, b, a), y1, y), jnp.where(ok, t, t1)

    y, t = jax.lax.cond(eqxi.unvmap_any(fired), back, lambda: (y1, t1))
    at_limit = jnp.where(fired, plant.nearest_limit(k, _as_rows(y[0])), 0).astype(jnp.int32)
    flags = plant.flags(k, _as_rows(y[0])) | at_limit | _solver_flag(sol.result)
    return tuple(stack_rows(part) if isinstance(part, tuple) else part for part in y), t, flags


def _solve(term, y0, t0, t1, args, cfg: SolverConfig, event, saveat):
    dt0 = cfg.dt if cfg.dt is not None else 1e-3
    return diffrax.diffeqsolve(
        term, cfg.make_solver(), t0, t1, dt0, y0, args=args, saveat=saveat,
        stepsize_controller=cfg.step_size_controller(), adjoint=cfg.make_adjoint(), event=event,
        max_steps=cfg.max_steps, throw=False,
    )


def _solver_flag(result):
    bad = (result != diffrax.RESULTS.successful) & (result != diffrax.RESULTS.event_occurred)
    return jnp.where(bad, FLAG_SOLVER, 0).astype(jnp.int32)


def rollout(plant: AbstractPlant, controller: AbstractController, gains, trajectory: AbstractTrajectory,
            *, start: str = "equilibrium", sample_rate: float | None = None,
            solver: SolverConfig = SolverConfig(), n_save: int = 0,
            layout: str = "arrays") -> Rollout:
    """Simulate one closed loop over ``[0, trajectory.horizon]`` (pure: jit, vmap and grad it).

    ``n_save`` > 0 also records ``n_save`` evenly spaced samples of the true pose, the
    reference and the forces (continuous mode; in sampled mode the sample instants).
    ``layout`` is how diffrax carries the state: ``"arrays"`` (one array per part, the
    fastest for one rollout) or ``"rows"`` (every component its own leaf, the fastest
    under ``jax.vmap``: :func:`_row_state`; :func:`~biglide_jax.vmapped_rollout` uses it).
    The results agree to rounding (the error norm sums in another order).
    """
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown state layout {layout!r}; allowed: {', '.join(LAYOUTS)}")
    loop = ClosedLoop(plant, controller, gains, trajectory)
    x0, c0, flag0 = initial_state(plant, controller, gains, trajectory.start, start)
    T = trajectory.horizon
    if sample_rate is None:
        return _continuous(loop, x0, c0, flag0, T, solver, n_save, layout)
    return _sampled(loop, x0, c0, flag0, T, float(sample_rate), solver, n_save, layout)


def _continuous(loop, x0, c0, flag0, T, cfg, n_save, layout):
    if layout == "rows":
        term = diffrax.ODETerm(loop.row_vector_field)
        y0 = _row_state(x0, c0, jnp.zeros(4, x0.dtype))
    else:
        term = diffrax.ODETerm(loop.vector_field)
        y0 = (x0, c0, jnp.zeros(4, x0.dtype))
    k = loop.prepare()
    if n_save > 0:
        def save_fn(t, y, k):
            ref, F, _ = loop.outputs(k, t, _as_rows(y[0]), _as_rows(y[1]))
            return (stack_rows(loop.plant.pose(k["plant"], _as_rows(y[0]))), stack_rows(ref.P),
                    stack_rows(F), None)

        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(t1=True),
                                      diffrax.SubSaveAt(ts=jnp.linspace(0.0, T, n_save), fn=save_fn)])
    else:
        saveat = diffrax.SaveAt(t1=True)
    sol = _solve(term, y0, 0.0, T, k, cfg, _event(loop.plant), saveat)
    (xT, _, cost), t_end, flags = _finish(loop.plant, term, sol, k, 0.0,
                                          0 if n_save > 0 else None)
    flags = flag0 | flags
    extra = {}
    if n_save > 0:
        P, P_ref, F, _ = sol.ys[1]
        extra = dict(ts=sol.ts[1], P=P, P_ref=P_ref, force=F)
    return Rollout(iae=cost[:2], isv=cost[2:], failure=flags, t_end=t_end, state0=x0,
                   final_state=xT, **extra)


def _sampled(loop, x0, c0, flag0, T, rate, cfg, n_save, layout):
    n = int(round(T * rate))
    if n < 1:
        raise ConfigError(f"sample rate {rate} Hz gives no sample over the horizon {T} s")
    h = T / n
    term = diffrax.ODETerm(loop.held_vector_field)
    event = _event(loop.plant)
    k = loop.prepare()

    def step(carry, i):
        x, c, cost, flags, t_end = carry
        t0 = i * h
        ref, F, dc = loop.outputs(k, t0, rows(x), rows(c))
        y = _row_state(x, cost) if layout == "rows" else (x, cost)
        sol = _solve(term, y, t0, t0 + h, (k, F), cfg, event, diffrax.SaveAt(t1=True))
        (x1, cost1), t1, new = _finish(loop.plant, term, sol, (k, F), t0)
        alive = flags == 0
        keep = lambda a, b: jnp.where(alive, a, b)
        c1 = c + h * stack_rows(dc) if dc else c
        carry = (keep(x1, x), keep(c1, c), keep(cost1, cost), keep(new, flags), keep(t1, t_end))
        samples = (t0, loop.plant.end_effector(x), stack_rows(ref.P), stack_rows(F))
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

    Compiled, one program per plant and controller structure, the plant's parameters,
    the gains and ``P0`` traced: the studies ask for it at every damping ratio, pose and
    controller, and run eagerly each call took about 2 s, most of a warm ``biglide
    reproduce`` (BENCHMARKS.md, log row 71).
    """
    return _linearised_jit(*_traced_arguments(plant, controller, gains, P0))


def solved_equilibrium(plant, controller, gains, P0):
    """:func:`equilibrium_state` compiled, for a caller outside a trace (one program per
    plant and controller structure, the plant's parameters, the gains and ``P0`` traced;
    see :func:`linearised_eigenvalues`)."""
    return _equilibrium_jit(*_traced_arguments(plant, controller, gains, P0))


def _traced_arguments(plant, controller, gains, P0):
    """The arguments with the plant's and the gains' numbers as arrays, which
    ``filter_jit`` traces (a Python float would be static: a compilation per value)."""
    plant, gains = (jax.tree.map(jnp.asarray, t) for t in (plant, gains))
    return plant, controller, gains, jnp.asarray(P0, dtype=float)


def _linearised_eigenvalues(plant, controller, gains, P0):
    x, c, flag = equilibrium_state(plant, controller, gains, P0)
    loop = ClosedLoop(plant.for_root_solve(), controller.for_root_solve(), gains, Hold(P0))
    n = x.shape[0]

    def field(z):
        dx, dc, _ = loop.vector_field(0.0, (z[:n], z[n:], jnp.zeros(4)))
        return jnp.concatenate([dx, dc])

    A = jax.jacfwd(field)(jnp.concatenate([x, c]))
    return jnp.linalg.eigvals(A), flag


# One-shot programs (a root solve and a Jacobian), compiled for a short compilation
# (sim/_jit.py, QUICK_COMPILE); inside other programs they take those programs' options
# (jax.jit takes compiler options at the top level only).
_linearised_jit = filter_jit(_linearised_eigenvalues, compiler_options=QUICK_COMPILE)
_equilibrium_jit = filter_jit(equilibrium_state, compiler_options=QUICK_COMPILE)
