r"""The engine under every command: fixed steps where they are verified, adaptive elsewhere.

:func:`run_members` runs stacked members (plants x gains x trajectories) and returns the
same arrays as :func:`~biglide_jax.sim.run_stacked`, the adaptive diffrax path, with
``engine="fast"`` (the default) reaching them by the fixed-step batch driver
(:func:`~biglide_jax.sim._fixedstep.integrate_uniform`, batch-last, on every device) under an
**accuracy contract checked per member**:

1. **The check at the base step.** Every member is integrated with the base step
   :math:`h` and with :math:`1.5h` (equal steps over the horizon :math:`T`: :math:`n =
   \max(2, \lceil T / dt \rceil)` steps of :math:`h = T / n \le dt`, and the nearest whole number
   to :math:`n / 1.5` for the other; every step size runs in the same compiled program,
   :func:`~biglide_jax.sim._fixedstep.integrate_uniform`, from start states solved once
   per member). For an explicit Runge-Kutta method of order :math:`p` in its asymptotic
   range, :math:`C_h - C = O(h^p)`, so :math:`|C_h - C_{1.5h}| \approx (1.5^p - 1)\,|C_h
   - C|` (6.6 for Tsit5). The member's result at :math:`h` is *accepted* when, for each
   criterion :math:`C` (IAE_x, IAE_y, ISV_1, ISV_2),

   .. math:: m_b\,|C_h - C_{1.5h}| \le r\,|C_h| + a_C,

   with the margin :math:`m_b` = ``contract.near_margin`` (10), :math:`r` =
   ``contract.rtol`` (1e-3) and :math:`a_C` an absolute floor for criteria at
   solver-noise level (IAE of an unloaded rigid computed-torque run), and the failure
   bits agree and the failure times differ by at most ``contract.t_tol`` (1e-5 s). A
   stiff member (a boundary layer past the method's stability limit, the exact sign)
   never passes: at :math:`1.5h` it blows up or its criteria jump.

   *Why* :math:`1.5h` *and not* :math:`2h`. Not every member is in the asymptotic range
   at the steps used, and two runs can agree by chance where both are off; the nearer
   the second step, the nearer it is to that range. The step doubling (:math:`h`
   against :math:`2h`) was this check first. On the runs of a sweep (perturbed plants,
   some linearly unstable at the start and held by friction and the sliding law) it
   accepted results outside the contract: 22 of 3,102 without a margin (a sensitive
   loop's error need not shrink with the step as the order says: one run 0.55 % off at
   4 and at 2 ms alike, 4e-5 at 1 ms; log row 69), and with its margin of 4 one of the
   24,576 runs of sweep samples 0-6,143 x T1-T4, at 2 ms, with IAE_x 1.22 times its
   tolerance off (sample 3,506, T3: its 2 and 4 ms runs agreed, its 3 ms run did not;
   log row 86). And :math:`2h` is often far from the asymptotic range where :math:`h`
   is in it: on the throughput problem's gain rows Tsit5's IAE_y is 1.3e-4 off at 2 ms
   and 2.4e-2 off at 4 ms, 185 times more where the order says 32. Against the adaptive
   reference at rtol 1e-10 on those 24,576 runs (the engine's policy simulated on the
   runs at every step, BENCHMARKS.md, log row 89), this check alone left none outside
   the contract, the worst at 0.78 of its tolerance (13 runs above 0.3 of it, 7 above
   0.5, 1 above 0.7, none above 0.9), where the code before it, which asked the step
   doubling and this check (at margin 8) of every run, or this one alone of a run the
   doubling missed by at most 2, left none outside either, its worst at 0.97 (12, 5, 1
   and 1); at margin 8 this check's worst was 0.97 too, with more runs near it (23, 10,
   3, 1). Without the :math:`2h` run an eval row whose run at :math:`h` is accepted
   costs 1.67 runs at :math:`h` instead of 2.17, and a sweep's fixed steps 7 % less.
2. **Refinement.** A member that fails the check is run again at :math:`h/2` and
   checked against its :math:`h` result by step doubling, :math:`m\,|C_{h/2} - C_h| \le
   r\,|C_{h/2}| + a_C` with the margin :math:`m` = ``contract.margin`` (4;
   :math:`|C_{h/2} - C_h| \approx (2^p - 1)|C_{h/2} - C|`, 31 for Tsit5: with the margin,
   no run of samples 0-512 and 768-1,280 of a sweep, 4,096 runs, was outside the
   contract; a margin of 2, or of 4 on the relative part only, left 1-2 outside; log row
   69), and so on ``refinements`` times. Not a member that failed (left the workspace)
   at both :math:`h` and :math:`1.5h`: its failure time converges far more
   slowly than the method's order (an unstable loop amplifies every error up to the
   crossing), so it goes to the adaptive path at once. (Measured on a sweep's runs: at
   2 ms none of those had failure times within 1e-5 s, median difference 9.7e-3 s,
   shrinking 4-8x per halving; BENCHMARKS.md, log rows 56 and 60.) Nor a member with the
   same failure bits at both steps whose error ratio (below; at the base step its
   ratio against :math:`1.5h` in a doubling's units, :func:`as_doubling_ratio`) exceeds
   :math:`2^{p L}`, with :math:`L` the refinements left and :math:`p` the method's order: it would need
   its error to shrink faster than the order gives at every halving left, and the
   refined members of a sweep shrink by a median of about 3 per halving, not 32 (of 625
   whose ratio exceeded 32 at 1 ms, 26 passed at 0.5 ms, a pass that costs about what
   the adaptive path does per member; BENCHMARKS.md, log row 71).
3. **Fallback.** A member still unverified runs with adaptive steps of its own
   (:func:`~biglide_jax.sim._lanes.integrate_adaptive`: Tsit5 with diffrax's error
   control, every member its own step size, on the fixed-step driver's batch-last
   layout and field, from the same start states) at ``engine.fallback``'s tolerances,
   rtol 1e-9 and atol 1e-12: at the adaptive path's default 1e-7 some failure times of a
   sweep's unstable members were up to 1.2e-4 s off, at 1e-8 up to 1.1e-5 s
   (:data:`FALLBACK`). Every member of a
   batch that the fixed-step driver cannot run (sampled control, time series asked for)
   or that the check cannot verify runs on the adaptive diffrax path (``solver``), the
   reference the tests compare against. The check cannot verify a discontinuous law (the exact sign,
   ``controller.discontinuous``): at fixed steps the force chatters across the switching
   surface with an energy (ISV) that does not shrink with the step, so :math:`C_h` and
   a coarser run can agree with each other and not with the solution (measured against
   :math:`C_{2h}`: ISV 100 times the converged one, both steps agreeing).

4. **Single precision** (``dtype="float32"``). The run at :math:`h`, the one reported, is
   integrated in float32 (state, constants and field; start states solved in float64),
   the :math:`1.5h` run in float64, and the same check compares them. The difference then
   holds the single-precision run's rounding error itself, not the difference of two
   runs' rounding (rounding that both would share, such as that of the constants or of
   the sample times, would cancel there), next to the truncation error the check
   measures. A member that misses it is run again at :math:`h` in float64 and goes on as
   in 1.-3.; ``float32`` says whose result was reported. Measured on the throughput
   problem's gain rows: every run within the contract (IAE_y, 1e-6 m s, is off by up to
   4 % in float32, under the 1e-7 m s floor). The float32 run itself takes half the time
   of the float64 one, but with the check's margin most of those rows' float32 IAE_y
   misses and is rerun, so ``biglide eval`` printed 1,916-2,210 rollouts/s against
   2,087-2,623 in float64 (BENCHMARKS.md, log row 69; 1,982 against 2,428 in row 70).

Every member reports which path gave its numbers (``engine``: 0 for :math:`h`, :math:`k`
for :math:`h/2^k`, -1 for adaptive; ``float32``: the base step's single-precision run)
and the error estimate of its last check (``error``: the largest
:math:`m_b|C_h - C_{1.5h}| / (r|C_h| + a_C)` at the base step, :math:`m|C_{h/2^k} -
C_{h/2^{k-1}}| / (r|C_{h/2^k}| + a_C)` at level :math:`k`; at most 1 when accepted, NaN
when adaptive).

**Determinism.** The fixed-step driver is elementwise along the batch and runs calls of
``lanes`` members per device while every device can be given one, the rest of a pass in
calls of 8, 64 or ``lanes`` (each padded; every size gives the same numbers bit for bit:
:func:`_calls`), and so is the adaptive fallback (queues of at most
:data:`FALLBACK_QUEUE` members on :data:`FALLBACK_LANES` lanes, each lane with its own
steps and members: :func:`_fallback_calls`); which members fall back depends on
each member's own numbers only. So a member's result is the same bit for bit whatever batch it is in,
the chunking and the number of devices (``tests/test_engine.py``).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._errors import ConfigError
from ._batch import LANES, METRIC_KEYS, batch_devices, run_stacked
from ._fixedstep import integrate_uniform, start_states
from ._jit import filter_jit
from ._lanes import ADAPTIVE_METHODS, integrate_adaptive
from ._solver import SOLVERS, SolverConfig, method_order

__all__ = ["ADAPTIVE", "DTYPES", "ENGINES", "FAST", "AccuracyContract", "Engine", "as_engine",
           "engine_labels", "run_members"]

ENGINES = ("fast", "adaptive")
# The fast engine's precision of the reported run at the base step (module doc, 4.); the
# 1.5h side of the check, the refinements and the adaptive path are float64 either way.
DTYPES = {"float64": None, "float32": "float32"}


@dataclasses.dataclass(frozen=True)
class AccuracyContract:
    """What every criterion the fast engine reports is checked against (module doc).

    ``iae_floor`` (m s) and ``isv_floor`` (N^2 s) are the absolute floors: an IAE under
    1e-7 m s is solver noise next to the 1e-5-1e-3 m s of tracking runs, and the ISV of
    any run that moves the robot is above 1e-2 N^2 s.

    ``near_margin``: the check at the base step accepts a difference of the runs at
    :math:`h` and :math:`1.5h` within the tolerance divided by it (module doc, 1.);
    ``margin`` is the refinements' step doubling's, on a difference of the runs at
    :math:`h/2^k` and :math:`h/2^{k-1}` (module doc, 2.).

    ``failed_criteria`` False is for a caller that reports nothing of a failed member but
    its failure and failure time (the tuner, whose cost of a failed scenario is a function
    of the failure time alone): a member that failed at both steps with the same bits is
    then judged on its failure times only, to ``t_tol``.
    """

    rtol: float = 1e-3
    iae_floor: float = 1e-7
    isv_floor: float = 1e-6
    t_tol: float = 1e-5
    failed_criteria: bool = True
    margin: float = 4.0
    near_margin: float = 10.0

    def __post_init__(self):
        for name in ("rtol", "iae_floor", "isv_floor", "t_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"accuracy contract {name} = {v!r} must be a finite number >= 0")
        for name in ("margin", "near_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 1):
                raise ConfigError(f"accuracy contract {name} = {v!r} must be a finite number >= 1")
        if not isinstance(self.failed_criteria, bool):
            raise ConfigError(f"accuracy contract failed_criteria = {self.failed_criteria!r} must be "
                              "True or False")

    def floors(self):
        return np.array([self.iae_floor] * 2 + [self.isv_floor] * 2)


# The fallback's tolerances, two decades below the adaptive path's default. Measured on
# the fallback members of three sweep chunks (256 samples x T1-T4 of `biglide sweep`'s
# defaults around the benchmark's parameters; 1,284 runs, most of them failed at both
# fixed steps), against the converged solve (rtol 1e-10): at rtol 1e-7 (atol 1e-10) this
# driver left 4 failure times of the first chunk outside the contract's 1e-5 s (up to
# 3.4e-5 s), diffrax's vmapped solve 5, 5 and 8 in the three (up to 1.2e-4 s, and one
# criterion at 1.6 times its tolerance); at 1e-8 (1e-11) 0, 0 and 2 (1.12e-5 s); at 1e-9
# (1e-12) none, the largest 2.2e-6 s. At 1e-9 this driver took 1.22-1.38 s for the 409
# runs of the third chunk, diffrax at 1e-7 1.13-1.19 s and at 1e-9 2.10-2.50 s
# (/work/exp15/chk*.py; BENCHMARKS.md, log row 75).
FALLBACK = SolverConfig(rtol=1e-9, atol=1e-12)


@dataclasses.dataclass(frozen=True)
class Engine:
    """Which engine runs a batch: ``kind`` "fast" (fixed steps under the accuracy
    contract, the default) or "adaptive" (diffrax, adaptive steps, every member).

    ``method`` and ``dt`` are the fast engine's Runge-Kutta method and base step (Tsit5,
    2 ms: most tracking runs pass at the first level); ``refinements`` is how many times a
    member is re-run at half the step before it falls back to the adaptive path;
    ``lanes`` the members per device per call; ``dtype`` "float32" runs the reported
    base-step run in single precision, checked against the float64 ``1.5h`` run (module
    doc, 4.); ``fallback`` the adaptive steps of a member the fixed steps did not verify
    (module doc, 3.).
    """

    kind: str = "fast"
    method: str = "tsit5"
    dt: float = 2e-3
    refinements: int = 2
    lanes: int = 256
    contract: AccuracyContract = AccuracyContract()
    dtype: str = "float64"
    fallback: SolverConfig = FALLBACK

    def __post_init__(self):
        if self.kind not in ENGINES:
            raise ConfigError(f"unknown engine {self.kind!r}; allowed: {', '.join(ENGINES)}")
        if self.method not in SOLVERS:
            raise ConfigError(f"unknown method {self.method!r} for the fast engine; allowed: "
                              f"{', '.join(SOLVERS)}")
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"fast engine step dt = {self.dt!r} must be a number > 0")
        if not (isinstance(self.refinements, int) and 0 <= self.refinements <= 6):
            raise ConfigError(f"refinements = {self.refinements!r} must be an integer in 0..6")
        # Calls of a whole number of the widest SIMD vectors (8 doubles) are the ones
        # measured lane-free: in a call of 6, XLA's CPU code rounds the adaptive driver's
        # lanes 4 and 5 differently (log row 76).
        if not (isinstance(self.lanes, int) and self.lanes >= 8 and self.lanes % 8 == 0):
            raise ConfigError(f"lanes = {self.lanes!r} must be a positive multiple of 8 (whole "
                              "SIMD vectors of 8 doubles; in other calls a member's numbers "
                              "can depend on its lane)")
        if self.dtype not in DTYPES:
            raise ConfigError(f"unknown engine dtype {self.dtype!r}; allowed: {', '.join(DTYPES)}")
        if not (isinstance(self.fallback, SolverConfig) and self.fallback.dt is None
                and self.fallback.solver in ADAPTIVE_METHODS):
            raise ConfigError(f"engine fallback {self.fallback!r} must be an adaptive SolverConfig "
                              f"(dt None) of one of {', '.join(ADAPTIVE_METHODS)}")
        if self.dtype != "float64" and self.kind != "fast":
            raise ConfigError(f"dtype {self.dtype!r} needs the fast engine (--engine fast): the "
                              "adaptive path runs in float64")


FAST = Engine()
ADAPTIVE = Engine(kind="adaptive")


def as_engine(engine) -> Engine:
    """``engine`` as an :class:`Engine` (a name: that kind with the default settings)."""
    if isinstance(engine, Engine):
        return engine
    if isinstance(engine, str):
        return Engine(kind=engine)
    raise ConfigError(f"engine {engine!r}: give 'fast', 'adaptive' or an Engine")


def _start_members(plant, controller, gains, traj, *, start):
    """The start states of stacked members on one device (one program per controller
    structure, shared by every pass of the step doubling)."""
    return start_states(plant, controller, gains, traj, (0, 0, 0), start)


# The controller is an argument (its arrays traced, the rest static), so that every
# controller of one structure shares the compiled programs: the capacity search and
# reproduce call the engine many times. The number of steps is traced too, so that one
# program serves every step size of the doubling and the refinements. One single-device
# program per call, dispatched to each device in turn (asynchronously, so the devices
# work together), as the adaptive path does: a program partitioned over the devices
# (``shard_map``) hung XLA's CPU runtime in some of the commands' runs.
_start_jit = filter_jit(_start_members)
_pass_jit = filter_jit(integrate_uniform)
_adaptive_jit = filter_jit(integrate_adaptive)


# Lanes of a call below the engine's ``lanes``, for the members of a pass that do not fill
# a call of ``lanes`` on every device (a refinement, the tuner's eight scenarios, a
# capacity round, the rest of a large pass): a member's numbers do not depend on the
# call's size (the driver is elementwise along the batch; bit for bit from 8 to 256
# lanes, tests/test_engine.py), its cost does. Per member, on one device, 1,000 Tsit5
# steps cost 0.48 ms in a call of 64 lanes, 0.44 in 128 and 0.47 in 256, 0.68 in 32 and
# 2.5 in 8 (BENCHMARKS.md, log row 71): the padding of a call of 256 is what is wasted.
_CALL_SIZES = (8, 64)
# What a call costs, in lanes of a large call: a call of fewer than about 40 lanes costs
# what one of 40 does, the time of its steps' fixed work (the figures above: 20 ms at 8
# lanes, 22 at 32, 31 at 64, 120 at 256 per 1,000 steps). Counted in lanes alone, the
# tuner's CMA-ES generation (72 runs, calls of 64) went in nine calls of 8, five on one
# device: 0.51-0.58 s a generation against 0.28-0.31 s in two calls of 64 (row 72).
_CALL_FLOOR = 40
# The adaptive fallback's calls (_adaptive_pass): queues of at most FALLBACK_QUEUE members
# on FALLBACK_LANES lanes, a lane taking the next member of its queue when its own has
# stopped. The fallback's members differ widely in their steps (the 415 of a sweep chunk,
# 256 samples x T1-T4: 1,017-4,704 at rtol 1e-7, median 1,939), and without the queue a
# call stepped until its slowest lane had stopped: calls of 64 sorted by failure time kept
# 60 % of their lane-steps busy (/work/exp15/lanes_steps.py). Those 415 members on two
# devices, one call of 64 lanes per 64 members (lanes_dev.py): 0.54-0.57 s in calls of 32,
# 0.41-0.42 s in 64, 0.95-0.96 s in 128 (diffrax vmapped, 64 lanes: 0.92-1.27 s); below
# about 40 lanes a step costs what one of 40 does (_CALL_FLOOR). BENCHMARKS.md, log row 75.
# Since a step's norms are written row by row (log row 91) a step of more lanes costs less
# per lane (at 256 lanes 60 us an iteration, where it had cost 139), and the 3,466
# fallback runs of 2,048 sweep samples took 2.29-3.01 s on 128 lanes with queues of 512
# against 2.90-3.12 s on 64 with queues of 256 (4.06-4.40 s before that change). A
# member's numbers do not depend on the lanes or the queue of its call (log row 91).
FALLBACK_LANES = 128
FALLBACK_QUEUE = 512


def _call_cost(size):
    return max(size, _CALL_FLOOR)


def _calls(count, lanes):
    """The calls of a pass of ``count`` members, ``[(first, end, lanes of the call,
    device)]``: calls of ``lanes`` while every device can be given one; the rest in calls
    of one size, ``lanes`` or one of :data:`_CALL_SIZES` below it, whichever costs the
    busiest device least (:func:`_call_cost`; the largest where equal, which makes
    fewer calls); each call on the device with the least cost so far."""
    devices = batch_devices()
    nd = len(devices)
    full = (count // (lanes * nd)) * nd
    rest = count - full * lanes
    sizes = [lanes] * full
    if rest:
        def busiest(size):  # the busiest device's cost with the rest in calls of ``size``
            return _ceil(_ceil(rest, size), nd) * _call_cost(size)

        options = sorted({s for s in _CALL_SIZES if s < lanes} | {lanes}, reverse=True)
        size = min(options, key=busiest)
        sizes += [size] * _ceil(rest, size)
    load, calls, first = [0] * nd, [], 0
    for size in sizes:
        d = load.index(min(load))
        load[d] += _call_cost(size)
        calls.append((first, min(first + size, count), size, devices[d]))
        first += size
    return calls


def _ceil(a, b):
    return -(-a // b)


def _padded(members, a, b, lanes):
    """Indices ``members[a:b]`` padded to ``lanes`` with copies of the first."""
    return np.concatenate([members[a:b], np.full(lanes - (b - a), members[a])])


def _per_device(program, arrays, members, controller, lanes):
    """``program(controller, *arrays of the call)`` for the ``members`` (indices) of the
    stacked NumPy pytrees ``arrays``, in the calls of :func:`_calls` (at most ``lanes``
    members each), each padded with copies of its first member; the calls are dispatched
    before any result is read, so the devices work together. Returns ``[(members in the
    call, outputs)]``."""
    local_ctrl, outs = {}, []
    for a, b, size, dev in _calls(len(members), lanes):
        idx = _padded(members, a, b, size)
        ctrl = local_ctrl.setdefault(dev, jax.device_put(controller, dev))
        outs.append((b - a, program(ctrl, *(jax.device_put(_take(x, idx), dev) for x in arrays))))
    return outs


def _start_pass(args, controller, start, lanes):
    """Every member's start state ``(x0, c0, flag0)`` as NumPy arrays."""
    n = int(jax.tree.leaves(args[0])[0].shape[0])
    outs = _per_device(lambda ctrl, p, g, t: _start_jit(p, ctrl, g, t, start=start),
                       args, np.arange(n), controller, lanes)
    return tuple(np.concatenate([np.asarray(o[i])[:m] for m, o in outs]) for i in range(3))


def _fixed_pass(args, starts, members, controller, method, n_steps, lanes, progress=None,
                dtype=None):
    """The ``members`` (indices) of ``args = (plants, gains, trajectories)`` (stacked,
    NumPy) from their ``starts``, in ``n_steps`` equal steps over the horizon (in
    ``dtype``, None: float64)."""
    outs = _per_device(lambda ctrl, p, g, t, x0, c0, f0: _pass_jit(p, ctrl, g, t, x0, c0, f0, method,
                                                                   np.int32(n_steps), dtype),
                       args + tuple(starts), members, controller, lanes)
    if progress is not None:
        progress.update(len(members))
    return _gathered(outs)


def _gathered(outs):
    return {k: np.concatenate([np.asarray(getattr(o, k))[:m] for m, o in outs]) for k in METRIC_KEYS}


def _fallback_calls(count):
    """The calls of the adaptive fallback for ``count`` members, ``[(positions, members
    of the call, lanes, device)]``: the members dealt over calls of at most
    :data:`FALLBACK_QUEUE` (at least one per device) in turn, position ``j`` to call ``j
    mod n`` (so that each call's queue keeps the order it is given, and every call, and
    so every device, gets a like share of the members that stop early and late: in
    consecutive runs of the order by failure time, every other call on the second
    device, one device held about 10 % more of a sweep chunk's steps than the other),
    each with :data:`FALLBACK_LANES` lanes; calls of 8 where every call holds at most 8."""
    devices = batch_devices()
    nd = len(devices)
    if count <= 8 * nd:
        size, lanes, n_calls = 8, 8, _ceil(count, 8)
    else:
        size, lanes = FALLBACK_QUEUE, FALLBACK_LANES
        n_calls = _ceil(max(nd, _ceil(count, size)), nd) * nd
    positions = (np.arange(i, count, n_calls) for i in range(n_calls))
    return [(pos, size, lanes, devices[i % nd]) for i, pos in enumerate(positions) if pos.size]


def _adaptive_pass(args, starts, members, controller, fallback: SolverConfig):
    """The ``members`` (indices) from their ``starts`` with adaptive steps of their own
    (:func:`~biglide_jax.sim._lanes.integrate_adaptive`, the ``fallback`` settings), in
    the calls of :func:`_fallback_calls` (each padded with copies of its first member,
    which its queue never runs), dispatched before any result is read."""
    arrays, local_ctrl, outs = args + tuple(starts), {}, []
    for pos, size, lanes, dev in _fallback_calls(len(members)):
        idx = _padded(members[pos], 0, pos.size, size)
        ctrl = local_ctrl.setdefault(dev, jax.device_put(controller, dev))
        p, g, t, x0, c0, f0 = (jax.device_put(_take(x, idx), dev) for x in arrays)
        outs.append((pos, _adaptive_jit(
            p, ctrl, g, t, x0, c0, f0, np.int32(pos.size), fallback.solver, fallback.rtol,
            fallback.atol, fallback.max_steps, lanes)))
    order = np.argsort(np.concatenate([pos for pos, _ in outs]), kind="stable")
    return {k: v[order] for k, v in _gathered([(pos.size, o) for pos, o in outs]).items()}


def engine_labels(engine, levels, float32=None) -> list[str]:
    """Each member's ``engine`` code as text: "fixed 2 ms" (the step that was verified;
    "fixed 2 ms float32" where ``float32``, run_members' array of that name, says the
    single-precision run was), or "adaptive"."""
    eng = as_engine(engine)
    single = np.zeros(len(np.asarray(levels)), bool) if float32 is None else np.asarray(float32)
    return ["adaptive" if int(v) < 0
            else f"fixed {eng.dt * 1e3 / 2 ** int(v):g} ms" + (" float32" if s else "")
            for v, s in zip(np.asarray(levels), single)]


def _take(tree, idx):
    return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def step_doubling_check(fine, coarse, contract: AccuracyContract):
    """Per member: (accepted, error ratio) of the ``fine`` result against the ``coarse``
    one (dicts of ``iae``, ``isv``, ``failure``, ``t_end`` arrays; module doc, 1.). The
    criteria are ``(members, k)`` arrays: per axis (k = 2), or, for a caller that reports
    only their sums over the axes, those sums (k = 1)."""
    dt = np.abs(np.asarray(fine["t_end"]) - np.asarray(coarse["t_end"]))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        ratio = contract.margin * np.maximum(*(
            np.max(np.abs(np.asarray(fine[k]) - np.asarray(coarse[k]))
                   / (contract.rtol * np.abs(np.asarray(fine[k])) + floor), axis=1)
            for k, floor in (("iae", contract.iae_floor), ("isv", contract.isv_floor))))
        if not contract.failed_criteria:
            failed = (np.asarray(fine["failure"]) != 0) & (np.asarray(coarse["failure"]) != 0)
            ratio = np.where(failed, dt / contract.t_tol, ratio)
    same_flags = fine["failure"] == coarse["failure"]
    t_ok = dt <= contract.t_tol
    ok = same_flags & t_ok & np.isfinite(ratio) & (ratio <= 1.0)
    return ok, np.where(np.isfinite(ratio), ratio, np.inf)


def base_contract(contract: AccuracyContract) -> AccuracyContract:
    """The contract of the check at the base step, of :math:`h` against :math:`1.5h`
    (module doc, 1.): the refinements' test with the margin ``contract.near_margin``."""
    return dataclasses.replace(contract, margin=contract.near_margin)


def near_steps(n_fine: int) -> int:
    """The steps of the base check's partner run, :math:`1.5h` (to the nearest whole
    number of steps over the horizon), for ``n_fine`` (at least 2) steps of :math:`h`."""
    return max(1, round(n_fine / 1.5))


def as_doubling_ratio(ratio, engine: Engine, n_fine: int):
    """The base check's error ``ratio`` (against :math:`1.5h`, margin ``near_margin``) in
    the units of a refinement's (against :math:`2h`, margin ``margin``), for
    :func:`_hopeful`: in the asymptotic range :math:`|C_h - C_{rh}| \approx (r^p - 1)
    |C_h - C|`, so the two ratios of one run stand as :math:`m (2^p - 1)` to
    :math:`m_b (r^p - 1)` (1.88 for Tsit5 with margins 4 and 10; module doc, 2.)."""
    p, c = method_order(engine.method), engine.contract
    r = n_fine / near_steps(n_fine)
    return ratio * (c.margin * (2.0 ** p - 1.0)) / (c.near_margin * (r ** p - 1.0))


def _refinable(fine, coarse):
    """Per member: whether a finer step may still verify it (not failed at both steps)."""
    return ~((fine["failure"] != 0) & (coarse["failure"] != 0))


def _hopeful(fine, coarse, ratio, engine, level):
    """Per member: whether the refinements left after ``level`` may still verify it, its
    error ``ratio`` shrinking by at most the method's :math:`2^p` per halving (module
    doc, 2.). A member that failed at one step only is given its refinements: its ratio
    compares a run cut short with one that was not, which says nothing of how the
    criteria converge (a step past the stability limit at the coarser step only)."""
    left = engine.refinements - level
    return ((ratio <= 2.0 ** (method_order(engine.method) * left))
            | (np.asarray(fine["failure"]) != np.asarray(coarse["failure"])))


def run_members(plants, controller, gains, trajectories, *, engine="fast",
                start: str = "equilibrium", sample_rate=None,
                solver: SolverConfig = SolverConfig(), n_save: int = 0, lanes: int = LANES,
                progress=None) -> dict:
    """Run stacked members on ``engine`` (module doc); ``solver`` and ``lanes`` are the
    adaptive diffrax path's (its settings and members per device per call: the
    ``"adaptive"`` engine, sampled control, time series, a discontinuous law), the
    fallback of the fast engine's unverified members is ``engine.fallback``.

    Returns numpy arrays keyed ``iae``, ``isv``, ``failure``, ``t_end``, ``engine`` and
    ``error`` (and the time series of :func:`~biglide_jax.sim.run_stacked` when
    ``n_save`` > 0, which the adaptive path gives).
    """
    eng = as_engine(engine)
    if (eng.kind == "adaptive" or sample_rate is not None or n_save > 0
            or getattr(controller, "discontinuous", False)):
        out = run_stacked(plants, controller, gains, trajectories, start=start,
                          sample_rate=sample_rate, solver=solver, n_save=n_save, lanes=lanes,
                          progress=progress)
        n = len(out["failure"])
        out["engine"] = np.full(n, -1, np.int32)
        out["error"] = np.full(n, np.nan)
        out["float32"] = np.zeros(n, bool)
        return out

    n = int(jax.tree.leaves(plants)[0].shape[0])
    if n == 0:
        raise ConfigError("run_members needs at least one member")
    args = tuple(jax.tree.map(np.asarray, a) for a in (plants, gains, trajectories))
    horizon = float(trajectories.horizon)
    starts = _start_pass(args, controller, start, eng.lanes)
    # Level k runs n_fine 2^k equal steps (at most dt at level 0); the base check's
    # partner, near_steps(n_fine).
    n_fine = max(2, int(np.ceil(horizon / eng.dt - 1e-9)))  # so that the partner has fewer
    steps = lambda n_steps, members, bar=None, dtype=None: _fixed_pass(
        args, starts, members, controller, eng.method, n_steps, eng.lanes, bar, dtype)
    run = lambda level, members, bar=None, dtype=None: steps(n_fine * 2 ** level, members, bar, dtype)
    every = np.arange(n)
    near = steps(near_steps(n_fine), every)
    fine = run(0, every, progress, DTYPES[eng.dtype])
    base = base_contract(eng.contract)
    ok, err = step_doubling_check(fine, near, base)
    single = ok.copy() if eng.dtype == "float32" else np.zeros(n, bool)
    redo = np.flatnonzero(~ok & _refinable(fine, near)) if eng.dtype == "float32" else []
    if len(redo):
        # Those the single-precision run did not verify start again from the float64 run
        # at h (module doc, 4.); one that failed at both steps goes to the adaptive path
        # below, as in float64.
        again = run(0, redo)
        ok_again, err_again = step_doubling_check(again, _take(near, redo), base)
        for k in METRIC_KEYS:
            fine[k][redo] = again[k]
        ok[redo], err[redo] = ok_again, err_again
    out = {k: np.array(fine[k]) for k in METRIC_KEYS}
    out["engine"] = np.where(ok, 0, -1).astype(np.int32)
    out["error"] = err.copy()
    out["float32"] = single

    # Members not yet verified, and their last result (the coarse side of the next check);
    # those that failed at both steps go to the adaptive path (module doc, 2.).
    refine = (~ok & _refinable(fine, near)
              & _hopeful(fine, near, as_doubling_ratio(err, eng, n_fine), eng, 0))
    adaptive = [np.flatnonzero(~ok & ~refine)]
    pending = np.flatnonzero(refine)
    last = {k: v[pending] for k, v in fine.items()}
    for level in range(1, eng.refinements + 1):
        if pending.size == 0:
            break
        finer = run(level, pending)
        ok, err = step_doubling_check(finer, last, eng.contract)
        for k in METRIC_KEYS:
            out[k][pending[ok]] = finer[k][ok]
        out["engine"][pending[ok]] = level
        out["error"][pending] = err
        refine = ~ok & _refinable(finer, last) & _hopeful(finer, last, err, eng, level)
        adaptive.append(pending[~ok & ~refine])
        last = {k: v[refine] for k, v in finer.items()}
        pending = pending[refine]
    pending = np.sort(np.concatenate(adaptive + [pending]))
    if pending.size:
        # The longest first, by their fixed-step failure times (the horizon where none):
        # a lane takes the next member of its call's queue when its own stops, so a call
        # ends with the last members it loaded, and the short ones make the shortest
        # tail. On 1,024 fallback runs of a sweep on 128 lanes, 32,683 iterations against
        # 35,011 the shortest first (90 against 84 % of the lane-steps busy; BENCHMARKS.md,
        # log row 93). (The order changes no member's numbers: the lanes are independent.)
        pending = pending[np.argsort(-out["t_end"][pending], kind="stable")]
        ref = _adaptive_pass(args, starts, pending, controller, eng.fallback)
        for k in METRIC_KEYS:
            out[k][pending] = ref[k]
        out["error"][pending] = np.nan
    return out
