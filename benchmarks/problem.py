"""The benchmarked closed loop, identical in every process of the benchmark.

``smc-bs`` (tanh switching, default gains at omega = 10 rad/s) on the elastic plant with
joint damping ratio 0.6, link measurement, T1, 2 s: as library objects
(:func:`problem`); ``baselines.reference_problem`` builds the same loop in the NumPy
reference model.
"""

from __future__ import annotations

import jax
import numpy as np

import biglide_jax as bj

ZETA = 0.6
GRAD_REF_DT = 6.25e-5  # s, the reference gradient's step (32 x finer than 2 ms)
OMEGA = 10.0
T1 = ((-0.04, 0.025), (0.04, 0.025), 1.0)
HORIZON = 2.0
BATCHES = (1, 64, 1024, 8192)
ACCURACY = 1e-3  # every criterion within this relative error of the reference
DT_CANDIDATES = (4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4)  # halving, as a user converges a step


def problem(b_t: float | None = None):
    """(plant params, nominal params, plant, controller, trajectory, default gains)."""
    p = bj.paper_params()
    b_t = bj.calibrate_damping(p, ZETA) if b_t is None else b_t
    p6 = p.replace(zeta_t=ZETA, b_t=b_t)
    plant = bj.ElasticPlant(p6, 0.0)
    ctrl = bj.make_controller("smc-bs", p)
    traj = bj.Quintic(T1[0], T1[1], T1[2], HORIZON)
    gains = ctrl.default_gains(OMEGA, traj.start)
    return p6, p, plant, ctrl, traj, gains


def gain_dict(gains) -> dict:
    """A gain pytree as ``{name: 2-vector}`` of NumPy floats."""
    return {k: np.asarray(getattr(gains, k), float) for k in gains.KEYS}


def gain_batch(gains, n: int, spread: float = 0.02, seed: int = 0):
    """``n`` gain sets: member 0 the default, the others K and beta scaled by 1 +- spread."""
    rng = np.random.default_rng(seed)
    scale = 1.0 + spread * rng.uniform(-1.0, 1.0, (n, 2, 2))
    scale[0] = 1.0
    base = jax.tree.map(np.asarray, gains)
    k = base.k[None] * scale[:, 0]
    beta = base.beta[None] * scale[:, 1]
    return type(gains)(k=k, beta=beta, gamma=np.broadcast_to(base.gamma, (n, 2)).copy(),
                       eps=np.broadcast_to(base.eps, (n, 2)).copy())


def rel_errors(iae, isv, ref) -> list[float]:
    """Relative errors of (IAE_x, IAE_y, ISV_1, ISV_2) against ``ref['iae'], ref['isv']``."""
    got = np.concatenate([np.asarray(iae, float), np.asarray(isv, float)])
    want = np.concatenate([ref["iae"], ref["isv"]])
    return [float(v) for v in (got - want) / np.abs(want)]


def solver_config(method: dict):
    """The :class:`bj.SolverConfig` of a method record (``solver`` "default" or fixed-step)."""
    if method["solver"] == "default":
        return bj.SolverConfig()
    return bj.SolverConfig(solver=method["solver"], dt=method["dt"])
