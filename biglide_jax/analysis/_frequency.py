"""Frequency-domain numbers of the linear models: responses, resonances and
antiresonances, loop-at-a-time margins, bandwidth, and the tables built from them.

Margins and bandwidth are python-control's (``control.margin``, ``control.bandwidth``)
on single-input single-output loops: a 2x2 loop transfer is read one axis at a time,
broken at that axis' force with the other axis' loop closed (loop-at-a-time margins).

python-control is imported inside the functions that use it: it takes about 1.5 s to
import (scipy.signal, matplotlib.pyplot), more than the rest of the package.
"""

from __future__ import annotations

import math

import numpy as np

from ..controllers import DEFAULT_OMEGA, PAPER_CONTROLLERS, make_controller
from ..plants import make_plant
from ..trajectories import PAPER_TRAJECTORIES
from ._linear import linearize

AXES = ("x", "y")
ACTUATORS = (1, 2)
# Poles and zeros slower than this (rad/s) are rigid-body ones, not resonances.
RIGID_BELOW = 1.0


def frequency_grid(lo: float = 1.0, hi: float = 1000.0, n: int = 2000) -> np.ndarray:
    return np.logspace(np.log10(lo), np.log10(hi), n)


def response(sys, omega) -> np.ndarray:
    """The complex response ``sys(j omega)``, shape [outputs, inputs, len(omega)]."""
    return np.asarray(sys(1j * np.asarray(omega, dtype=float), squeeze=False))


def _pairs(roots):
    """Complex pairs above RIGID_BELOW as ``[{omega, zeta}]`` (upper half-plane only), by
    frequency."""
    out = []
    for z in np.asarray(roots, dtype=complex):
        w = abs(z)
        if z.imag > 1e-9 * max(w, 1.0) and w > RIGID_BELOW:
            out.append(dict(omega=float(w), zeta=float(-z.real / w)))
    return sorted(out, key=lambda d: d["omega"])


def resonances(sys) -> list[dict]:
    """The oscillating pole pairs: natural frequency (rad/s) and damping ratio."""
    import control
    return _pairs(control.poles(sys))


def _channel(sys, i) -> str:
    return f"{sys.input_labels[i]} -> {sys.output_labels[i]}"


def antiresonances(sys) -> list[dict]:
    """The oscillating zero pairs of each diagonal channel ``input_i -> output_i``."""
    import control
    out = []
    for i in range(min(sys.ninputs, sys.noutputs)):
        out += [dict(channel=_channel(sys, i), **z) for z in _pairs(control.zeros(sys[i, i]))]
    return out


def peaks(sys, omega=None) -> list[dict]:
    """Local maxima of ``|G_ii(j omega)|`` of each diagonal channel on the grid ``omega``:
    the frequency (rad/s) and the magnitude (dB)."""
    omega = frequency_grid() if omega is None else np.asarray(omega, dtype=float)
    H = np.abs(response(sys, omega))
    out = []
    for i in range(min(sys.ninputs, sys.noutputs)):
        m = H[i, i]
        k = np.flatnonzero((m[1:-1] > m[:-2]) & (m[1:-1] > m[2:])) + 1
        out += [dict(channel=_channel(sys, i), omega=float(omega[j]), magnitude_db=float(20 * np.log10(m[j])))
                for j in k]
    return out


def axis_loops(loop) -> list:
    """The loop transfer of each axis, broken at its force with the other axis' loop
    closed (negative feedback); for a 1x1 loop the loop itself."""
    import control
    n = loop.ninputs
    if n == 1:
        return [loop]
    out = []
    for i in range(n):
        others = np.eye(n)
        others[i, i] = 0.0
        out.append(control.feedback(loop, others)[i, i])
    return out


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def margins(loop) -> list[dict]:
    """Per actuator (input) of ``loop``: ``control.margin`` of its loop-at-a-time
    transfer, as gain margin (ratio and dB), phase margin (deg) and the two crossover
    frequencies (rad/s); ``None`` where a margin does not exist (no crossing)."""
    import control
    out = []
    for a, li in zip(ACTUATORS, axis_loops(loop)):
        gm, pm, wcg, wcp = control.margin(li)
        gm_db = 20 * math.log10(gm) if gm is not None and math.isfinite(gm) and gm > 0 else None
        out.append(dict(actuator=a, gain_margin=_finite(gm), gain_margin_db=gm_db, phase_margin_deg=_finite(pm),
                        phase_crossover=_finite(wcg), gain_crossover=_finite(wcp)))
    return out


def bandwidth(closed_loop) -> list[dict]:
    """Per axis, ``control.bandwidth`` (-3 dB below the DC gain, rad/s) of the closed
    loop's ``r_i -> P_i`` channel, with its DC gain."""
    import control
    out = []
    for i, a in enumerate(AXES):
        ch = closed_loop[i, i]
        out.append(dict(axis=a, bandwidth=_finite(control.bandwidth(ch)), dc_gain=_finite(np.real(ch.dcgain()))))
    return out


def closed_loop_stable(closed_loop) -> tuple[bool, float]:
    """Whether every closed-loop pole has Re < 0, and the largest real part."""
    import control
    worst = float(np.max(np.real(control.poles(closed_loop))))
    return worst < 0, worst


def margin_rows(params, gains_by_controller=None, *, poses=None, omega: float = DEFAULT_OMEGA,
                label: str = "") -> list[dict]:
    """Loop-at-a-time margins on the elastic plant (no payload, link measurement, friction
    off) at each pose of ``poses`` (default: T1's and T2's start) for every controller.

    ``gains_by_controller``: ``{name: gains}`` (for example tuned gains); default: every
    registered controller with its pole-placement gains at ``omega`` at that pose. One row
    per controller, pose and actuator, with ``label`` in the ``gains`` column; the
    bandwidth is that of the closed loop's axis of the same index (x for actuator 1).
    """
    poses = poses or {"T1 start": PAPER_TRAJECTORIES["T1"][0], "T2 start": PAPER_TRAJECTORIES["T2"][0]}
    plant = make_plant(params, "elastic", 0.0, friction="none")
    names = list(gains_by_controller) if gains_by_controller else list(PAPER_CONTROLLERS)
    rows = []
    for name in names:
        ctrl = make_controller(name, params)
        for where, P0 in poses.items():
            g = gains_by_controller[name] if gains_by_controller else ctrl.default_gains(omega, P0)
            lin = linearize(plant, P0, ctrl, g)
            stable, worst = closed_loop_stable(lin.closed_loop)
            bw = bandwidth(lin.closed_loop)
            for m, b in zip(margins(lin.loop), bw):
                rows.append(dict(controller=name, gains=label, pose=where, **m, axis=b["axis"],
                                 bandwidth=b["bandwidth"], closed_loop_stable=stable, max_real_pole=worst))
    return rows
