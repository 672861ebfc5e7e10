"""Criteria and time series of named controllers x trajectories x payloads on one plant:
the runs that ``biglide reproduce`` and its sections are made of."""

from __future__ import annotations

from ..controllers import DEFAULT_OMEGA, design_measurement, make_controller
from ..model._params import Params
from ..plants._modes import calibrate_damping
from ..plants._registry import make_plants
from ..sim._batch import criteria_rows, stack
from ..sim._closedloop import SolverConfig
from ..sim._engine import as_engine, run_members
from ..trajectories._trajectories import paper_trajectory

N_SAVE = 201  # samples of each plotted time series


def saved_samples(n_save: int, engine) -> int:
    """The samples of the time series a study's runs compute: ``n_save``, or :data:`N_SAVE`
    on the adaptive engine, where none may be wanted.

    On the adaptive path a run that saves a series and one that does not are two compiled
    programs (each several seconds to trace and compile), while saving 201 samples of a
    run costs little, and no number: diffrax interpolates the saved samples within its
    steps, so the steps and the criteria are those of the run without them. So a study
    without figures, the sensitivity study or a payload-capacity search, runs the program
    of the study with them (BENCHMARKS.md, log row 83)."""
    return N_SAVE if as_engine(engine).kind == "adaptive" else n_save


def with_zeta(params: Params, zeta: float) -> Params:
    """``params`` at joint damping ratio ``zeta`` (``b_t`` recalibrated; the same object
    when it is already there)."""
    if abs(zeta - float(params.zeta_t)) < 1e-15:
        return params
    return params.replace(zeta_t=zeta, b_t=calibrate_damping(params, zeta))


def study(params, kind, controllers, trajectories, dms, *, measurement=None, gains=None,
          omega=DEFAULT_OMEGA, progress=None, solver=SolverConfig(), n_save=N_SAVE, engine="fast",
          model=None):
    """Criteria rows and time series (``n_save`` samples each; none with 0) for controllers
    x trajectories x dms on the plant ``kind`` with ``params``, the controllers on the
    nominal ``model`` (default: ``params``), ``measurement`` None meaning each
    controller's design measurement (``design_measurement``); on ``engine`` (the adaptive
    path when series are asked for: :func:`~biglide_jax.sim.run_members`)."""
    model = params if model is None else model
    rows, series = [], {}
    for name in controllers:
        ctrl = make_controller(name, model)
        members = [(t, dm) for t in trajectories for dm in dms]
        trajs = [paper_trajectory(t) for t, _ in members]
        meas = design_measurement(name) if measurement is None else measurement
        plants = make_plants(params, kind, [dm for _, dm in members], measurement=meas)
        g = [gains[name] if gains else ctrl.default_gains(omega, tr.start) for tr in trajs]
        out = run_members(plants, ctrl, stack(g), stack(trajs), n_save=saved_samples(n_save, engine),
                          progress=progress, solver=solver, engine=engine)
        for i, ((t, dm), row) in enumerate(zip(members, criteria_rows(out))):
            rows.append(dict(controller=name, trajectory=t, dm=dm, **row))
            if n_save > 0:
                series[(name, t, dm)] = dict(ts=out["ts"][i], P=out["P"][i], P_ref=out["P_ref"][i],
                                             force=out["force"][i], failure=row["failure"])
    return rows, series
