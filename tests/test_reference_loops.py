"""Whole closed loops against the independent NumPy model integrated by SciPy.

The library's ``rollout`` (diffrax, adaptive Tsit5 at rtol 1e-10) against
``benchmarks/reference_model.py`` (MODEL.md written again in NumPy, no ``biglide_jax``)
under ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10), over short moves (0.3 s):

* every controller on the rigid plant and on the elastic plant, each controller meeting
  link and motor measurement, smooth and exact friction, continuous and sampled control
  (zero-order hold at 500 Hz; the reference's own ``sampled_rollout``), and encoders
  quantised inside a sampled loop;
* per case two members in one compiled call: pole-placement gains scaled differently per
  axis (so a swapped axis shows), with the payload 0 on some cases (IAE compared at
  dm = 0 too) and 0.5 kg on the others, and weak gains (omega = 3 rad/s, switching gain
  2 m/s^2) with the paper's payload, which fall: failure, reason and time are compared.

Both sides start from their own computation of the plant's rest state with the
controller state zero. Every criterion agrees within ``RTOL`` = 1e-3 relative, or
``IAE_FLOOR`` absolute for an IAE (on the rigid plant a model-based law tracks exactly
and both sides report their truncation error, below 1e-9 m s). The failure time: the
reference locates the crossing, the library's boolean event stops at the end of the step
in which it holds, so ``t_ref <= t_lib <= t_ref (1 + RTOL) + T_FLOOR``; the criteria of a
failed member are compared over the library's ``[0, t_lib]``.
"""

from __future__ import annotations

import numpy as np
import pytest

import biglide_jax as bj
import reference_model as rm

PARAMS = bj.paper_params()
PD = PARAMS.as_dict()
HORIZON = 0.3
RATE = 500.0  # Hz
QUANTUM = 2e-5  # m
SOLVER = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=100_000)
RTOL = 1e-3
IAE_FLOOR = 1e-8  # m s
T_FLOOR = 2e-4  # s
MOVES = (((-0.02, 0.03), (0.02, 0.04), 0.2), ((0.01, 0.05), (-0.01, 0.035), 0.25))
AXIS_SCALE = np.array([0.9, 1.15])  # per-axis factors on the design gains


def _cases():
    """(controller, plant, friction, measurement, sample rate, quantum, payload of member 0)."""
    out = []
    for i, name in enumerate(bj.CONTROLLERS):
        one, other = ("link", "motor") if i % 2 == 0 else ("motor", "link")
        dm0 = (0.0, 0.5)[i % 2]
        out += [(name, "rigid", None, "link", (None, RATE)[i % 2], 0.0, dm0),
                (name, "elastic", "smooth", one, None, 0.0, 0.5 - dm0),
                (name, "elastic", "exact", other, RATE, 0.0, dm0)]
    out += [("pid-joint", "rigid", None, "link", RATE, QUANTUM, 0.3),
            ("pid-op", "elastic", "smooth", "motor", RATE, QUANTUM, 0.0)]
    return out


CASES = _cases()


def _case_id(case):
    name, plant, fr, ms, rate, q, _ = case
    parts = [name, plant] + ([fr, ms] if plant == "elastic" else [])
    parts += ["sampled" if rate else "continuous"] + (["quantised"] if q else [])
    return "-".join(parts)


def _gains(ctrl, P0, weak):
    """Design gains at P0 scaled per axis, or weak ones that cannot hold the payload."""
    if weak:
        g = ctrl.default_gains(3.0, np.asarray(P0))
        for key in ("eta", "gamma"):
            if key in g.KEYS:
                g = g.replace(**{key: np.full(2, 2.0)})
        return g
    g = ctrl.default_gains(10.0, np.asarray(P0))
    return g.replace(**{k: np.asarray(getattr(g, k)) * (1.0 if k == "eps" else AXIS_SCALE)
                        for k in g.KEYS})


def _plants(kind, friction, measurement, quantum, dm):
    if kind == "rigid":
        lib, ref = bj.RigidPlant(PARAMS, dm), rm.RigidPlant(PD, dm)
    else:
        lib = bj.ElasticPlant(PARAMS, dm, friction=friction, measurement=measurement)
        ref = rm.ElasticPlant(PD, dm, friction=friction, measurement=measurement)
    if quantum:
        lib, ref = bj.SensedPlant(lib, quantum=quantum), rm.QuantisedPlant(ref, quantum)
    return lib, ref


def _reference(ref_plant, ctrl_name, gains, move, rate, until=None):
    P0, P1, tm = move
    ctrl = rm.Controller(ctrl_name, PD, "tanh")
    g = {k: np.asarray(getattr(gains, k), float) for k in gains.KEYS}
    traj = rm.Quintic(P0, P1, tm)
    x0 = ref_plant.rest_state(P0)
    kw = dict(x0=x0, c0=np.zeros(ctrl.n_state), method="DOP853", rtol=1e-10, atol=1e-13)
    if rate is None:
        return rm.rollout(ref_plant, ctrl, g, traj, HORIZON if until is None else until,
                          events=until is None, **kw)
    return rm.sampled_rollout(ref_plant, ctrl, g, traj, HORIZON, rate, events=until is None,
                              until=until, **kw)


def _close(name, lib, ref, floor=0.0):
    lib, ref = np.asarray(lib, float), np.asarray(ref, float)
    for i in range(lib.size):
        assert abs(lib[i] - ref[i]) <= max(RTOL * abs(ref[i]), floor), (
            f"{name}[{i}]: library {lib[i]:.10g}, SciPy reference {ref[i]:.10g}")


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_closed_loop_matches_scipy(case):
    name, kind, friction, measurement, rate, quantum, dm0 = case
    ctrl = bj.make_controller(name, PARAMS)
    members = [(MOVES[0], dm0, False), (MOVES[1], float(PARAMS.dm_paper), True)]
    libs, refs, gains, trajs = [], [], [], []
    for move, dm, weak in members:
        lp, rp = _plants(kind, friction, measurement, quantum, dm)
        libs.append(lp)
        refs.append(rp)
        gains.append(_gains(ctrl, move[0], weak))
        trajs.append(bj.Quintic(*move, HORIZON))
    out = bj.vmapped_rollout(bj.stack(libs), ctrl, bj.stack(gains), bj.stack(trajs),
                             start="rest", sample_rate=rate, solver=SOLVER)
    for j, (move, dm, weak) in enumerate(members):
        ref = _reference(refs[j], name, gains[j], move, rate)
        np.testing.assert_allclose(np.asarray(out.state0[j]), ref["x0"], rtol=0, atol=1e-12)
        code = int(out.failure[j])
        assert bj.failure_reason(code) == ref["reason"], (j, bj.failure_reason(code), ref)
        # the design gains hold the move, the weak ones fall (so the failure time is compared)
        assert ref["failed"] == weak, (j, ref["reason"], ref["t_end"])
        t_lib = float(out.t_end[j])
        if ref["failed"]:
            assert ref["t_end"] - 1e-12 <= t_lib <= ref["t_end"] * (1 + RTOL) + T_FLOOR, (
                t_lib, ref["t_end"])
            ref = _reference(refs[j], name, gains[j], move, rate, until=t_lib)
        else:
            assert t_lib == pytest.approx(HORIZON, abs=1e-12)
            np.testing.assert_allclose(np.asarray(out.final_state[j]), ref["final"], rtol=1e-4,
                                       atol=1e-8)
        _close("iae", out.iae[j], ref["iae"], IAE_FLOOR)
        _close("isv", out.isv[j], ref["isv"])

