"""Closed-loop poles from the closed loop itself, not from the polynomial the gains came from.

* Rigid plant, dm = 0, at the design pose: the eigenvalues of the Jacobian of the whole
  closed-loop field (``ClosedLoop.vector_field``: plant, measurement, controller, the
  reference held at the pose) at the closed loop's rest state, by ``jax.jacfwd`` and, as
  a second opinion, by central finite differences, equal the design poles
  ``controller.poles(gains, P0)``. The gains place distinct poles per axis (one axis a
  complex pair), so a swapped axis or gain shows. Where the design's assumptions hold
  exactly: the model-based laws on the paper's robot; ``pid-op`` on a symmetric robot
  (m2 = m1, ms2 = ms1: the operational inertia is diagonal, and the gravity load seen
  through J^T is constant); ``pid-joint`` on a symmetric robot without gravity at the
  height where the joint inertia is diagonal (found from the NumPy model). The
  sliding-mode laws with a switching gain: the boundary layer adds ``eta/eps``
  (``gamma/eps``) to the linear gain, and the poles move as the formula says.
* The paper's (asymmetric) robot with a payload, every controller (distinct design
  poles: near a repeated pole eigenvalues are ill-conditioned): the library's
  Jacobian eigenvalues equal those of a finite-difference Jacobian of the NumPy
  reference model's closed-loop field at its own ``fsolve`` rest state.
* ``linearised_eigenvalues`` on the elastic plant with a payload (no friction, as the
  report uses it, at damping ratio 0.1, and smooth friction at 0.3): equal to the eigenvalues of the NumPy
  model's finite-difference Jacobian at its rest state, and the stability verdicts agree.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import biglide_jax as bj
import reference_model as rm

EQUILIBRIUM = eqx.filter_jit(bj.equilibrium_state)
PARAMS = bj.paper_params()
SYM = PARAMS.replace(m2=PARAMS.m1, ms2=PARAMS.ms1)
POSES = ((-0.04, 0.025), (0.03, 0.06))
EPS = 0.05
# Per axis: three poles (x real, y a real pole and a complex pair), rad/s.
CUBIC_POLES = (np.array([-6.0, -10.0, -15.0]), np.array([-9.0, -7.0 + 5.0j, -7.0 - 5.0j]))
PAIR_POLES = (np.array([-6.0, -11.0]), np.array([-8.0, -14.0]))


def _cubic(poles):
    """(c2, c1, c0) of prod (s - p)."""
    c = np.real(np.poly(poles))
    return c[1], c[2], c[3]


def design_gains(ctrl, P0, switching=0.0):
    """Gains placing :data:`CUBIC_POLES` / :data:`PAIR_POLES` by the design formulas."""
    c2, c1, c0 = (np.array(v) for v in zip(*(_cubic(p) for p in CUBIC_POLES)))
    if ctrl.name == "ctc":
        return bj.CTCGains(kp=jnp.asarray(c1), kd=jnp.asarray(c2), ki=jnp.asarray(c0))
    if ctrl.name.startswith("pid"):
        m = np.asarray(ctrl.effective_mass(jnp.asarray(P0)))
        return bj.PIDGains(gp=jnp.asarray(m * c1), gd=jnp.asarray(m * c2), gi=jnp.asarray(m * c0))
    a = -np.array([p[0] for p in PAIR_POLES])
    b = -np.array([p[1] for p in PAIR_POLES])
    sw, eps = jnp.full(2, switching), jnp.full(2, EPS)
    if ctrl.name == "smc":
        return bj.SMCGains(lam=jnp.asarray(a), k=jnp.asarray(b), eta=sw, eps=eps)
    # smc-bs: s^2 + (K + beta) s + (K beta + 1) = (s + a)(s + b)
    s_, p_ = a + b, a * b - 1.0
    K = 0.5 * (s_ - np.sqrt(s_ * s_ - 4 * p_))
    return bj.SMCBSGains(k=jnp.asarray(K), beta=jnp.asarray(s_ - K), gamma=sw, eps=eps)


def boundary_layer_poles(name, g):
    """The linear poles with the switching term's slope at S = 0 added (tanh: eta/eps)."""
    out = []
    for i in range(2):
        if name == "smc":
            out += [-float(g.lam[i]), -(float(g.k[i]) + float(g.eta[i]) / float(g.eps[i]))]
        else:
            K, b = float(g.k[i]), float(g.beta[i]) + float(g.gamma[i]) / float(g.eps[i])
            out += list(np.roots([1.0, K + b, K * b + 1.0]))
    return np.array(out, dtype=complex)


def matched(got, want, rtol, atol=0.0):
    """Each wanted eigenvalue has its own computed one within ``rtol`` of its modulus
    (plus ``atol``)."""
    got, want = list(np.asarray(got, complex)), list(np.asarray(want, complex).ravel())
    assert len(got) == len(want), (got, want)
    for w in sorted(want, key=lambda v: (-abs(v), v.imag)):
        j = int(np.argmin([abs(g - w) for g in got]))
        assert abs(got[j] - w) <= rtol * abs(w) + atol, (w, got)
        got.pop(j)


def fd_jacobian(f, z, h):
    """Central differences of f at z, step h[i] in coordinate i."""
    cols = []
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = h[i]
        cols.append((np.asarray(f(z + e)) - np.asarray(f(z - e))) / (2 * h[i]))
    return np.stack(cols, 1)


def _loop_field(plant, ctrl, gains, P0, z):
    """The closed-loop field on (plant state, controller state), the reference held at P0."""
    loop = bj.ClosedLoop(plant, ctrl, gains, bj.Hold(P0))
    n = plant.state_size
    dx, dc, _ = loop.vector_field(0.0, (z[:n], z[n:], jnp.zeros(4)))
    return jnp.concatenate([dx, dc])


# compiled once per plant and controller kind, whatever the pose, gains and parameters
FIELD = eqx.filter_jit(_loop_field)
JACOBIAN = eqx.filter_jit(lambda plant, ctrl, gains, P0, z: jax.jacfwd(
    lambda u: _loop_field(plant, ctrl, gains, P0, u))(z))


def library_jacobians(plant, ctrl, gains, P0):
    """The rest state, and the closed-loop Jacobian there by jacfwd and by differences."""
    x, c, flag = EQUILIBRIUM(plant, ctrl, gains, jnp.asarray(P0))
    assert int(flag) == 0
    P0 = jnp.asarray(P0, dtype=float)
    field = lambda z: FIELD(plant, ctrl, gains, P0, jnp.asarray(z))
    z = np.asarray(jnp.concatenate([x, c]))
    assert float(jnp.max(jnp.abs(field(z)))) < 1e-9  # a rest state indeed
    A = np.asarray(JACOBIAN(plant, ctrl, gains, P0, jnp.asarray(z)))
    B = fd_jacobian(field, z, 1e-6 * np.maximum(np.abs(z), 1e-2))
    return z, A, B


def _pid_joint_decoupled_height(p):
    """The y where the symmetric robot's joint inertia M J^-1 is diagonal (NumPy model)."""
    pr = p.as_dict()

    def off_diagonal(y):
        (m11, m12, _, _), _ = rm.model_terms(pr, y, 0.0, *rm.nominal_masses(pr))
        return 0.5 * m11 - 0.5 * m12 * rm.strut_c(pr["a"], y) / y

    return brentq(off_diagonal, 0.01, 0.065, xtol=1e-15)


def _exact_cases():
    out = []
    for name in ("ctc", "smc", "smc-bs"):
        out += [(name, PARAMS, P0) for P0 in POSES]
    out += [("pid-op", SYM, P0) for P0 in POSES]
    nograv = SYM.replace(g=0.0)
    out.append(("pid-joint", nograv, (0.01, _pid_joint_decoupled_height(nograv))))
    return out


EXACT = _exact_cases()


@pytest.mark.parametrize("name,params,P0", EXACT,
                         ids=[f"{n}-{'paper' if p is PARAMS else 'symmetric'}-y{P0[1]:.3f}"
                              for n, p, P0 in EXACT])
def test_jacobian_poles_equal_design_poles(name, params, P0):
    ctrl = bj.make_controller(name, params)
    gains = design_gains(ctrl, P0)
    want = np.asarray(ctrl.poles(gains, jnp.asarray(P0)))
    # the design poles are the ones asked for (the gains formulas above are right)
    matched(want.ravel(), np.concatenate(CUBIC_POLES if want.shape[1] == 3 else PAIR_POLES),
            1e-9)
    _, A, B = library_jacobians(bj.RigidPlant(params, 0.0), ctrl, gains, P0)
    matched(np.linalg.eigvals(A), want, 1e-8)
    matched(np.linalg.eigvals(B), want, 1e-5)


@pytest.mark.parametrize("name", ["smc", "smc-bs"])
def test_boundary_layer_moves_the_poles(name):
    ctrl = bj.make_controller(name, PARAMS)
    P0 = POSES[0]
    gains = design_gains(ctrl, P0, switching=0.4)
    want = boundary_layer_poles(name, gains)
    assert not np.allclose(np.sort_complex(want), np.sort_complex(np.asarray(ctrl.poles(gains, P0)).ravel()))
    _, A, B = library_jacobians(bj.RigidPlant(PARAMS, 0.0), ctrl, gains, P0)
    matched(np.linalg.eigvals(A), want, 1e-8)
    matched(np.linalg.eigvals(B), want, 1e-5)


def _reference_jacobian(ref_plant, name, gains, P0):
    """The NumPy model's closed loop at its own rest state: FD Jacobian of (x, c)."""
    ctrl = rm.Controller(name, PARAMS.as_dict(), "tanh")
    g = {k: np.asarray(getattr(gains, k), float) for k in gains.KEYS}
    x, c = rm.equilibrium(ref_plant, ctrl, g, P0, tol=1e-10)
    f = rm.closed_loop_field(ref_plant, ctrl, g, rm.Hold(tuple(P0)))
    n = x.size + c.size
    z = np.concatenate([x, c])
    fz = lambda u: f(0.0, np.concatenate([u, np.zeros(4)]))[:n]
    return z, fd_jacobian(fz, z, 1e-6 * np.maximum(np.abs(z), 1e-2))


@pytest.mark.parametrize("name", list(bj.PAPER_CONTROLLERS))
def test_rigid_jacobian_equals_reference_model(name):
    """The paper's robot with a payload: nothing is exact, two models must agree."""
    P0, dm = POSES[0], 0.4
    ctrl = bj.make_controller(name, PARAMS)
    gains = design_gains(ctrl, P0, switching=40.0)  # the default switching gain holds dm
    z, A, _ = library_jacobians(bj.RigidPlant(PARAMS, dm), ctrl, gains, P0)
    zr, R = _reference_jacobian(rm.RigidPlant(PARAMS.as_dict(), dm), name, gains, P0)
    np.testing.assert_allclose(z, zr, rtol=1e-8, atol=1e-11)
    ev = np.linalg.eigvals(R)
    matched(np.linalg.eigvals(A), ev, 1e-5)


LINEARISED = eqx.filter_jit(bj.linearised_eigenvalues)
# each controller once (one compilation each), the damping ratio and friction alternating
ELASTIC_CASES = [(name, (0.1, 0.3)[i % 2], ("none", "smooth")[i % 2])
                 for i, name in enumerate(bj.PAPER_CONTROLLERS)]


@pytest.mark.parametrize("name,zeta,friction", ELASTIC_CASES,
                         ids=[f"{n}-zeta{z}-{f}" for n, z, f in ELASTIC_CASES])
def test_linearised_eigenvalues_elastic(name, zeta, friction):
    p = PARAMS.replace(zeta_t=zeta, b_t=bj.calibrate_damping(PARAMS, zeta))
    P0, dm = POSES[1], 0.2
    ctrl = bj.make_controller(name, PARAMS)
    gains = design_gains(ctrl, P0, switching=0.4)
    ev, flag = LINEARISED(bj.ElasticPlant(p, dm, friction=friction), ctrl, gains, jnp.asarray(P0))
    assert int(flag) == 0
    _, R = _reference_jacobian(rm.ElasticPlant(p.as_dict(), dm, friction=friction), name, gains, P0)
    want = np.linalg.eigvals(R)
    scale = np.max(np.abs(want))
    got = np.asarray(ev)
    matched(got, want, 1e-6, atol=1e-6 * scale)
    assert (np.max(got.real) > 0) == (np.max(want.real) > 0)
