r"""The fixed-step batch driver: the closed loops of a whole batch, batch-last.

:func:`batched_rollout` runs a batch of closed loops (any of plant, gains and trajectory
batched along a leading axis, as with ``jax.vmap(rollout, in_axes=...)``) and returns the
same :class:`~biglide_jax.Rollout` as that vmap would, for fixed-step solver settings
(``SolverConfig(dt=...)``), continuous control and metrics only. It is pure: jit it,
differentiate it in forward or reverse mode.

It integrates the very field of :class:`~biglide_jax.sim.ClosedLoop` (the plant's,
controller's and reference's row methods and the criteria), on a different layout:

* **Batch-last.** The state of the whole batch is one ``(n, B)`` array, the batch the
  minor (contiguous) axis; the field sees its rows (``(B,)`` each) and every XLA kernel
  is a vectorised loop over members. Under ``vmap`` the state would be ``(B, n)`` and
  every stacked derivative an interleaved, unvectorised store (twice slower on CPU,
  BENCHMARKS.md).
* **Constants once.** ``ClosedLoop.prepare`` runs once per rollout (the model's mass
  numbers, reciprocals of widths and times), outside the step loop.
* **No adaptive machinery.** A fixed-step explicit Runge-Kutta step (any tableau of
  ``SolverConfig``) in ``lax.scan``: no error norm, no step-size control, no event
  machinery; the failure check (workspace, stroke, non-finite) is done after each step
  and a failed member is frozen from then on, as diffrax's terminating event would.

Semantics are those of :func:`~biglide_jax.rollout` with the same ``SolverConfig``: the
same steps, the same failure bits and times (``tests/test_fixedstep.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError
from .._failure import FLAG_NONFINITE, FLAG_SOLVER
from .._rows import batch_last_rows, computed_once, rows, stack_rows
from ._adjoint import ADJOINTS, scan_steps
from ._batch import vmap_layout, vmap_members
from ._closedloop import ClosedLoop, Rollout, initial_state, rollout
from ._crossing import locate_in_step, step_back
from ._solver import SolverConfig, explicit_tableau

__all__ = ["ADJOINTS", "batch_size", "batched_rollout", "integrate", "integrate_uniform",
           "normalise_axes", "start_states"]


def _rk_stages(f, a, c, need, t, h, Z, first=None):
    """The stage derivatives of one explicit Runge-Kutta step of ``dZ/dt = f(t, Z)`` from
    ``(t, Z)`` (None for a stage not ``need``-ed); ``first``: ``f(t, Z)`` when known (the
    last stage of the step before, for a first-same-as-last pair). ``h`` a number, or one
    per member (a ``(B,)`` row: the adaptive driver's lanes)."""
    ks = []
    for i in range(len(need)):
        if not need[i]:
            ks.append(None)
            continue
        if i == 0 and first is not None:
            ks.append(first)
            continue
        zi = Z
        for j in range(i):
            if a[i - 1][j] != 0.0:
                zi = zi + (h * a[i - 1][j]) * ks[j]
        ks.append(f(t + c[i] * h, zi))
    return ks


def _rk_combine(Z, h, w, ks):
    """``Z + h * sum_i w_i k_i`` over the weights ``w`` that are not zero."""
    inc = None
    for i in range(len(w)):
        if w[i] != 0.0:
            term = w[i] * ks[i]
            inc = term if inc is None else inc + term
    return Z + h * inc


def _rk_step(f, a, b, c, need, t, h, Z):
    """One explicit Runge-Kutta step of ``dZ/dt = f(t, Z)`` with the tableau (a, b, c)."""
    return _rk_combine(Z, h, b, _rk_stages(f, a, c, need, t, h, Z))


def _locate_crossings(field, margin, tableau, Z1, t1, h, crossed):
    """The state and time where each ``crossed`` member's margin reached zero, within the
    step of size ``h`` that ended at ``t1`` in state ``Z1`` (:func:`locate_in_step`).

    The driver keeps no history, so the step's start is recovered by one step of the same
    Runge-Kutta method backwards from ``Z1`` (local error O(h^5)).
    """
    Z0, f0, f1 = step_back(field, tableau, t1, h, Z1)
    return locate_in_step(margin, Z0, f0, Z1, f1, t1, h, crossed)[:2]


def batch_size(args, axes) -> int:
    """The number of members of ``(plant, gains, trajectory)`` batched along ``axes``."""
    for arg, ax in zip(args, axes):
        if ax is not None:
            leaves = [x for x in jax.tree.leaves(arg) if hasattr(x, "shape") and x.ndim > 0]
            if leaves:
                return leaves[0].shape[0]
    raise ConfigError("batched_rollout needs at least one of plant, gains, trajectory batched "
                      "(in_axes 0); for one rollout use rollout()")


def normalise_axes(in_axes):
    axes = (in_axes,) * 3 if in_axes is None or isinstance(in_axes, int) else tuple(in_axes)
    if len(axes) != 3 or any(ax not in (None, 0) for ax in axes):
        raise ConfigError(f"in_axes = {in_axes!r}: give 0 or None for each of (plant, gains, "
                          "trajectory)")
    return axes


def batched_rollout(plant, controller, gains, trajectory, *, in_axes=(None, 0, None),
                    start: str = "equilibrium", solver: SolverConfig = SolverConfig(dt=2e-3),
                    dtype=None, adjoint: str = "checkpoint") -> Rollout:
    """Closed loops of a batch, as ``jax.vmap(rollout, in_axes)`` but faster (module doc).

    ``in_axes``: for each of ``(plant, gains, trajectory)``, 0 (stacked with a leading
    batch axis, e.g. by :func:`~biglide_jax.stack`) or ``None`` (shared by every member);
    the controller is always shared. ``solver`` must have a fixed step ``dt`` for the fast
    path (the default, Tsit5 with 2 ms steps, meets 1e-3 on the criteria of smc-bs / T1;
    halve ``dt`` to check another case); an adaptive one (``dt=None``) falls back to
    ``jax.vmap(rollout)``. ``dtype`` ``jnp.float32`` integrates in single precision (the
    equilibrium start is solved in the default precision first; twice as fast, but on
    smc-bs / T1 IAE_y is then off by about 1 %: check it is accurate enough for the use).
    ``adjoint`` is how reverse-mode AD runs the loop backwards
    (:func:`~biglide_jax.sim._adjoint.scan_steps`): ``"checkpoint"`` (default: the exact
    derivative of the discrete scheme, each step recomputed; forward mode works too),
    ``"store"`` (every step's intermediates stored) or ``"continuous"`` (the continuous
    adjoint, integrated backwards by RK4 on the same grid: the fastest measured gradient,
    accurate to the order of the integration; reverse mode only).

    Returns a :class:`~biglide_jax.Rollout` whose arrays have a leading batch axis.
    """
    axes = normalise_axes(in_axes)
    if adjoint not in ADJOINTS:
        raise ConfigError(f"unknown adjoint {adjoint!r}; allowed: {', '.join(ADJOINTS)}")
    if solver.dt is None:
        n = batch_size((plant, gains, trajectory), axes)
        layout = vmap_layout(n)

        def one(pl, g, tr):
            return rollout(pl, controller, g, tr, start=start, solver=solver, layout=layout)

        return vmap_members(one, n, axes, plant, gains, trajectory)
    batch_size((plant, gains, trajectory), axes)  # refuses an unbatched call
    x0, c0, flag0 = start_states(plant, controller, gains, trajectory, axes, start)
    return integrate(plant, controller, gains, trajectory, x0, c0, flag0, solver, dtype, adjoint)


def start_states(plant, controller, gains, trajectory, axes, start):
    """The initial states of a batch (vmapped :func:`initial_state`): arrays [B, ...]."""
    return jax.vmap(lambda pl, g, tr: initial_state(pl, controller, g, tr.start, start),
                    in_axes=axes)(plant, gains, trajectory)


def _step_segments(T, dt, n, n_run):
    """diffrax's ConstantStepSize steps as ``(first, count, h)`` segments: a first step of
    dt, then step ends at k T / n (n = ceil(T / dt)), the last one exactly at T; when dt
    divides T all n steps are dt. Step sizes are Python constants: a traced step size
    costs XLA 3x here (BENCHMARKS.md)."""
    h_u = T / n
    if n == 1:
        return [(0, 1, T)]
    if abs(h_u - dt) <= 1e-12 * dt:
        return [(0, n_run, dt)]
    return [(0, 1, dt), (1, 1, 2.0 * h_u - dt), (2, n_run - 2, h_u)]


class _Loop:
    """The pieces of a batch's fixed-step integration, shared by both loops below: the
    batch-last start state ``Z0``, the prepared constants ``coef``, the field on the
    packed state, the failure check and one step ``advance`` of the tableau."""

    def __init__(self, plant, controller, gains, trajectory, x0, c0, tableau, dtype):
        B = x0.shape[0]
        self.plant, self.x0 = plant, x0
        self.n_x, self.n_c = n_x, n_c = x0.shape[-1], c0.shape[-1]
        self.ftype = ftype = jnp.dtype(dtype) if dtype is not None else x0.dtype
        # Built row by row (not as a transpose, whose column-major layout XLA would carry
        # into the loop): the batch must be the minor axis of the loop state.
        zero = jnp.zeros((B,), ftype)
        self.Z0 = jnp.stack([x0[:, i].astype(ftype) for i in range(n_x)]
                            + [c0[:, i].astype(ftype) for i in range(n_c)] + [zero] * 4)
        loop = ClosedLoop(plant, controller, gains, trajectory)
        # The field and the failure check take the constants explicitly (``coef``), so
        # that the continuous adjoint can differentiate the field with respect to them.
        self.coef = jax.tree.map(
            lambda v: v.astype(ftype) if jnp.issubdtype(jnp.result_type(v), jnp.floating) else v,
            loop.prepare())
        self.loop, self.tableau = loop, tableau

    def field(self, coef, t, Z):
        # Not _jit.traced_once, as diffrax's terms are: this driver's trace is short (0.2 s
        # a pass), and inside the continuous adjoint's custom_vjp the nested program leaked
        # a tracer of the tuner's fast gradient (UnexpectedTracerError; log row 77).
        # The stage state, the measurement, the force and the values the plant's and the
        # controller's rows share are each computed once (_rows.computed_once): XLA would
        # otherwise recompute them inside every kernel that reads them, which made a
        # Tsit5 step of 256 members cost twice as much (BENCHMARKS.md, log row 84).
        with batch_last_rows():
            z = rows(computed_once(Z))
            n_x, n_c = self.n_x, self.n_c
            dx, dc, dcost = self.loop.field(coef, t, z[:n_x], z[n_x:n_x + n_c], once=True)
        return stack_rows(dx + dc + dcost).astype(Z.dtype)

    def flags_of(self, coef, Z):
        return self.plant.flags(coef["plant"], rows(Z)[:self.n_x])

    def advance(self, coef, carry, t, h):
        Z, flags, t_end = carry
        a, b, c, need = self.tableau
        Z1 = _rk_step(lambda t_, Z_: self.field(coef, t_, Z_), a, b, c, need, t, h, Z)
        alive = flags == 0
        Z = jnp.where(alive[None, :], Z1, Z)
        new = jnp.where(alive, self.flags_of(coef, Z1), flags)
        t_end = jnp.where(alive & (new != 0), t + h, t_end)
        return Z, new, t_end

    def start(self, t_stop):
        B = self.Z0.shape[1]
        return self.Z0, jnp.zeros((B,), jnp.int32), jnp.full((B,), t_stop, self.ftype)

    def finish(self, carry, h_end, flag0, solver_flag):
        """The rollout from the loop's final carry: failure times located at the crossing
        of the limit, not at the end of the step (of size ``h_end``) that crossed it."""
        ZT, flags, t_end = carry
        coef, n_x = self.coef, self.n_x
        crossed = (flags != 0) & ((flags & FLAG_NONFINITE) == 0)

        def relocate(ZT, t_end):
            return _locate_crossings(lambda t_, Z_: self.field(coef, t_, Z_),
                                     lambda Z_: self.plant.margin(coef["plant"], rows(Z_)[:n_x]),
                                     self.tableau, ZT, t_end, h_end, crossed)

        ZT, t_end = jax.lax.cond(jnp.any(crossed), relocate, lambda Z_, t_: (Z_, t_), ZT, t_end)
        return self.result(ZT, flags, t_end, flag0,
                           jnp.where(flags == 0, solver_flag, 0).astype(jnp.int32))

    def result(self, ZT, flags, t_end, flag0, solver_flag):
        """The rollout of a loop's final state ``ZT`` (batch-last), its failure bits and
        times, the start's bits ``flag0`` and the solver's ``solver_flag``."""
        flags = flag0 | flags | self.flags_of(self.coef, ZT) | solver_flag
        return rollout_of(self.x0, self.n_c, ZT, flags, t_end)


def rollout_of(x0, n_c, ZT, flags, t_end):
    """The :class:`~biglide_jax.Rollout` of final batch-last states ``ZT`` (plant state,
    ``n_c`` controller-state rows, the four criteria) from the start states ``x0``."""
    n_x = x0.shape[-1]
    xT = jnp.stack([ZT[i] for i in range(n_x)], axis=-1).astype(x0.dtype)
    cost = jnp.stack([ZT[n_x + n_c + i] for i in range(4)], axis=-1).astype(x0.dtype)
    return Rollout(iae=cost[:, :2], isv=cost[:, 2:], failure=flags.astype(jnp.int32),
                   t_end=t_end.astype(x0.dtype), state0=x0, final_state=xT)


def integrate(plant, controller, gains, trajectory, x0, c0, flag0, solver, dtype,
              adjoint="checkpoint"):
    """The fixed-step integration of a batch from its initial states (batch-last inside),
    on diffrax's ``ConstantStepSize`` grid of ``solver.dt`` (:func:`_step_segments`), each
    segment one ``lax.scan`` that reverse-mode AD runs back by ``adjoint``."""
    T = float(trajectory.horizon)
    dt = float(solver.dt)
    n = max(1, int(np.ceil(T / dt - 1e-9)))
    n_run = min(n, int(solver.max_steps))
    t_stop = T if n_run == n else (dt if n_run == 1 else n_run * (T / n))
    lp = _Loop(plant, controller, gains, trajectory, x0, c0, solver.tableau(), dtype)
    coef, ftype = lp.coef, lp.ftype

    carry = lp.start(t_stop)
    for first, count, h in _step_segments(T, dt, n, n_run):
        count = min(count, n_run - first)
        if count <= 0:
            continue
        if first == 1:  # the odd second step starts at dt
            carry = lp.advance(coef, carry, jnp.asarray(dt, ftype), h)
        elif count == 1 and first == 0:
            carry = lp.advance(coef, carry, jnp.asarray(0.0, ftype), h)
        else:
            carry = scan_steps(lp.advance, lp.field, h, first, count, coef, carry, ftype, adjoint)
    # the size of the step that ended at t_end: the segment whose span holds t_end
    spans, end = [], 0.0
    for first, count, h in _step_segments(T, dt, n, n_run):
        end += h * max(0, min(count, n_run - first))
        spans.append((end, h))
    t_end = carry[2]
    h_end = jnp.full_like(t_end, spans[-1][1])
    for end, h in reversed(spans[:-1]):
        h_end = jnp.where(t_end <= end * (1.0 + 1e-12), h, h_end)
    return lp.finish(carry, h_end, flag0, FLAG_SOLVER if n_run < n else 0)


def integrate_uniform(plant, controller, gains, trajectory, x0, c0, flag0, method, n_steps,
                      dtype=None):
    """``n_steps`` equal steps of ``T / n_steps`` over the horizon ``T`` with the explicit
    Runge-Kutta ``method`` (a name of :data:`SOLVERS`): the forward-only
    loop of the engine (:mod:`._engine`), not differentiable in reverse mode.

    ``n_steps`` may be traced (the loop is a ``while_loop`` with the step size a runtime
    value), so one compiled program serves every step size of a controller structure:
    the engine's check and refinements run four step sizes, each of which would
    otherwise be a compilation of its own. A traced step size costs nothing measurable
    here (an A/B of this loop against the scan with the step as a constant, 256 members:
    74.7 against 85.4 ms); what once cost 3x was a step chosen per step by ``where``
    (BENCHMARKS.md, row 9).
    """
    lp = _Loop(plant, controller, gains, trajectory, x0, c0, explicit_tableau(method),
               dtype)
    T = float(trajectory.horizon)
    n_steps = jnp.asarray(n_steps, jnp.int32)
    h = (jnp.asarray(T, lp.ftype) / n_steps.astype(lp.ftype))

    def body(k, carry):
        return lp.advance(lp.coef, carry, k.astype(lp.ftype) * h, h)

    carry = jax.lax.fori_loop(0, n_steps, body, lp.start(T))
    return lp.finish(carry, jnp.full_like(carry[2], h), flag0, 0)
