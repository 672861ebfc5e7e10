r"""Linear models of the plant, the controller, the loop and the closed loop (python-control).

Every matrix is the Jacobian (``jax.jacfwd``) of the field the simulator integrates, at
a rest point: nothing is derived by hand, so the linear models follow any change of the
plants or the laws.

- The plant: ``plant.vector_field(state, force)`` at ``plant.rest_state(P0)`` under
  ``plant.holding_force(P0)``, from the actuator forces to the measured pose
  (``plant.measure(state).P``) or the measured joint positions (``.q``): link side or
  motor side as the plant's ``measurement`` says. Its poles are the plant's modes
  (:func:`biglide_jax.modes` for the undamped plant).
- The controller: ``controller.force(gains, measurement, reference, state)`` with its
  own state, from the reference pose and the whole measurement ``(P, dP, q, dq)`` to the
  forces, at the closed loop's equilibrium holding ``P0``.
- The loop transfer, broken at the actuator forces: :math:`L = -K_m G_m`, with
  :math:`G_m` the plant from the forces to the measurement and :math:`K_m` the
  controller's part in the measurement (for a law linear in the error
  :math:`e = P_d - \hat P`, :math:`K_m = -K_e` and :math:`L = K_e G_m`).
- The closed loop, from the reference pose to the true pose: the plant and the
  controller joined by their signal names (``control.interconnect``); its poles are the
  eigenvalues of :func:`biglide_jax.linearised_eigenvalues`.

Signals: forces ``Gamma_1, Gamma_2``; measurement ``P_x, P_y, dP_x, dP_y, q_1, q_2,
dq_1, dq_2`` (with the ``both`` measurement also the motor encoders ``qa_1, qa_2, dqa_1,
dqa_2``); reference ``r_x, r_y``; true pose ``x, y``.

python-control is imported inside the functions that use it: it takes about 1.5 s to
import (scipy.signal, matplotlib.pyplot), more than the rest of the package.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError
from ..plants import Measurement
from ..sim._closedloop import solved_equilibrium
from ..trajectories import RefSample

FORCES = ("Gamma_1", "Gamma_2")
MEASUREMENT = ("P_x", "P_y", "dP_x", "dP_y", "q_1", "q_2", "dq_1", "dq_2")
MOTOR = ("qa_1", "qa_2", "dqa_1", "dqa_2")  # the motor encoders, with the ``both`` measurement
REFERENCE = ("r_x", "r_y")
POSE = ("x", "y")
OUTPUTS = {"pose": ("P_x", "P_y"), "joint": ("q_1", "q_2")}


def _measurement_vector(plant, state):
    m = plant.measure(state)
    return jnp.concatenate([m.P, m.dP, m.q, m.dq] + ([m.qa, m.dqa] if m.has_motor else []))


def _measurement(v):
    extra = (v[8:10], v[10:12]) if v.shape[0] == 12 else ()
    return Measurement(v[0:2], v[2:4], v[4:6], v[6:8], *extra)


def _measurement_names(plant):
    """The measurement's signal names: with ``both``, the motor encoders' too."""
    return MEASUREMENT + (MOTOR if getattr(plant, "measurement", "link") == "both" else ())


def _np(a):
    return np.asarray(a, dtype=float)


def plant_ss(plant, state, force, *, output: str = "pose", name: str = "plant") -> control.StateSpace:
    """The plant linearised at ``state`` under ``force``: forces to the ``output``
    (``pose``: the measured pose; ``joint``: the measured joint positions; ``all``: the
    whole measurement and the true pose, the form the loop is built from)."""
    import control
    if output not in (*OUTPUTS, "all"):
        raise ConfigError(f"unknown output {output!r}; allowed: {', '.join(OUTPUTS)}, all")
    state = jnp.asarray(state, dtype=float)
    force = jnp.asarray(force, dtype=float)
    A, B = jax.jacfwd(plant.vector_field, argnums=(0, 1))(state, force)
    names = _measurement_names(plant) + POSE
    C = jax.jacfwd(lambda x: jnp.concatenate([_measurement_vector(plant, x), plant.end_effector(x)]))(state)
    C = _np(C)
    if output != "all":
        keep = [names.index(n) for n in OUTPUTS[output]]
        C, names = C[keep], OUTPUTS[output]
    return control.ss(_np(A), _np(B), C, np.zeros((len(names), 2)), inputs=list(FORCES),
                      outputs=list(names), name=name)


def controller_ss(controller, gains, measurement, P0, state, *, name: str = "controller"):
    """``controller.force`` linearised at ``(measurement, reference P0 at rest, state)``:
    inputs the reference ``r_x, r_y`` and the measurement, outputs the forces, states the
    controller's own (none for the sliding modes: a static gain)."""
    import control
    P0 = jnp.asarray(P0, dtype=float)
    m0 = jnp.asarray(measurement, dtype=float)
    c0 = jnp.asarray(state, dtype=float)
    zero = jnp.zeros(2)

    def law(c, r, m):
        F, dc = controller.force(gains, _measurement(m), RefSample(r, zero, zero), c)
        return F, dc

    (Fc, Fr, Fm), (dcc, dcr, dcm) = jax.jacfwd(law, argnums=(0, 1, 2))(c0, P0, m0)
    n = c0.shape[0]
    A = _np(dcc).reshape(n, n)
    nm = m0.shape[0]
    B = np.hstack([_np(dcr).reshape(n, 2), _np(dcm).reshape(n, nm)])
    C = _np(Fc).reshape(2, n)
    D = np.hstack([_np(Fr), _np(Fm)])
    meas_names = MEASUREMENT + (MOTOR if nm == 12 else ())
    return control.ss(A, B, C, D, inputs=list(REFERENCE + meas_names), outputs=list(FORCES),
                      name=name)


@dataclasses.dataclass
class LinearModels:
    """The linear models of one plant at one pose, and of a loop with a controller there.

    ``plant``: forces to the measured pose (or joints) at the plant's own rest state.
    With a controller: ``controller`` (reference and measurement to forces), ``loop``
    (the 2x2 loop transfer at the actuator forces), ``closed_loop`` (reference pose to
    true pose) and ``equilibrium_flag`` (0 when the closed loop has a rest state holding
    ``P0``; the models are then taken at the plant's rest state instead).
    """

    plant: control.StateSpace
    pose: np.ndarray
    controller: control.StateSpace | None = None
    loop: control.StateSpace | None = None
    closed_loop: control.StateSpace | None = None
    equilibrium_flag: int = 0


def linearize(plant, P0, controller=None, gains=None, *, output: str = "pose") -> LinearModels:
    """Linear models (``control.StateSpace``) of ``plant`` at pose ``P0`` and, given a
    controller and its gains, of its loop and closed loop there (see the module doc).

    The payload is the plant's ``dm``; the measurement (link or motor side) its
    ``measurement``. For a plant whose rest force is set-valued (exact stick friction) the
    single-valued law of ``plant.for_root_solve()`` is used, as the equilibrium solve does.
    """
    import control
    P0 = jnp.asarray(P0, dtype=float)
    rplant = plant.for_root_solve()
    G = plant_ss(rplant, rplant.rest_state(P0), rplant.holding_force(P0), output=output)
    if controller is None:
        return LinearModels(plant=G, pose=np.asarray(P0))
    if gains is None:
        raise ConfigError("linearize: a controller needs its gains")
    rctrl = controller.for_root_solve()
    x, c, flag = solved_equilibrium(plant, controller, gains, P0)
    m = _measurement_vector(rplant, x)
    K = controller_ss(rctrl, gains, m, P0, c)
    zero = jnp.zeros(2)
    F = rctrl.force(gains, _measurement(m), RefSample(P0, zero, zero), c)[0]
    Gm = plant_ss(rplant, x, F, output="all", name="plant")
    loop = -(K[:, len(REFERENCE):] * Gm[:len(_measurement_names(rplant)), :])
    closed = control.interconnect([Gm, K], inputs=list(REFERENCE), outputs=list(POSE),
                                  name="closed_loop")
    return LinearModels(plant=G, pose=np.asarray(P0), controller=K, loop=loop,
                        closed_loop=closed, equilibrium_flag=int(flag))
