"""Batch evaluation of many gain sets over scenarios (trajectories x payloads).

A gain table has one row per gain set and one column per gain key of the controller
(the ``--gains`` keys of ``biglide simulate``): ``k`` applies to both axes, ``k_x`` and
``k_y`` to one axis each. The whole table is validated before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
import time

import jax
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .._errors import ConfigError, GainError
from ..controllers import controller_class, make_controller
from ..model._params import Params, paper_params
from ..sim._engine import Engine, as_engine, engine_labels, run_members
from ..sim._closedloop import SolverConfig, failure_reason
from ..sim._workers import overlapped
from ..trajectories._trajectories import paper_trajectory
from ._dask import check_cluster_options, cluster_client, map_chunks
from ..plants._registry import make_plants
from ._table import CRITERIA_TYPES, typed_frame

AXES = ("x", "y")


@dataclasses.dataclass
class GainTable:
    """Validated gain rows: ``values[key]`` is an array [rows, 2]; ``valid`` marks usable rows."""

    keys: tuple
    values: dict
    valid: np.ndarray
    problems: dict  # row index -> message

    @property
    def n_rows(self) -> int:
        return len(self.valid)


def gain_columns(keys) -> list[str]:
    return [f"{k}_{a}" for k in keys for a in AXES]


def read_table(path) -> pd.DataFrame:
    """The gain table in ``path`` (.csv read as text, so every cell is validated alike, or .parquet)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise GainError(f"gains file {str(path)!r} does not exist")
    try:
        if path.suffix.lower() == ".parquet":
            return pd.read_parquet(path)
        if path.suffix.lower() == ".csv":
            return pd.read_csv(path, dtype=str, keep_default_na=False)
    except Exception as err:  # pandas raises many types for malformed files
        raise GainError(f"gains file {str(path)!r} is malformed: {err}") from None
    raise GainError(f"gains file {str(path)!r}: unknown format {path.suffix!r}; allowed: .csv, .parquet")


def parse_gain_table(frame, controller: str, *, skip_invalid: bool = False, source: str = "gains file",
                     header_lines: int = 1) -> GainTable:
    """Validate a table of gain rows for ``controller`` (see the module docstring).

    Refuses (``GainError``) a missing or unknown column, or, unless ``skip_invalid``, any
    negative, NaN or non-numeric value, naming the 1-based data row, the file line and the
    column (``row 2 (line 3), column k_x``). With ``skip_invalid`` bad rows are kept out
    and reported in ``problems``.
    """
    keys = controller_class(controller).gains_type.KEYS
    cols = [str(c) for c in frame.columns]
    allowed = set(keys) | set(gain_columns(keys))
    unknown = [c for c in cols if c not in allowed and c != "gain_id"]
    if unknown:
        raise GainError(f"{source}: unknown column(s) {', '.join(unknown)} for {controller}; allowed: "
                        f"{', '.join(keys)} (both axes) or {', '.join(gain_columns(keys))} (per axis)")
    for k in keys:
        both, per = k in cols, [f"{k}_{a}" in cols for a in AXES]
        if both and any(per):
            raise GainError(f"{source}: column {k} and {k}_x/{k}_y both given; use one form")
        if not both and not all(per):
            missing = k if not any(per) else [f"{k}_{a}" for a, p in zip(AXES, per) if not p][0]
            raise GainError(f"{source}: missing column {missing} (gain keys of {controller}: {', '.join(keys)})")
    n = len(frame)
    values = {k: np.full((n, 2), np.nan) for k in keys}
    valid = np.ones(n, dtype=bool)
    problems = {}
    # Each column's cells read once (a DataFrame lookup per cell took 0.8 s per 1,000 rows
    # under the profiler, most of a warm `biglide eval` of 8,192 rows; BENCHMARKS.md, log
    # row 71); the cells are those ``frame[col].iloc[i]`` gives.
    columns = {(k, j): k if k in cols else f"{k}_{a}" for k in keys for j, a in enumerate(AXES)}
    cells = {col: frame[col].to_numpy() for col in set(columns.values())}
    for i in range(n):
        for k in keys:
            for j in range(len(AXES)):
                col = columns[k, j]
                raw = cells[col][i]
                msg = _bad_value(raw, k)
                if msg is None:
                    values[k][i, j] = float(raw)
                    continue
                text = f"{source}: row {i + 1} (line {i + 1 + header_lines}), column {col}: value {raw!r} {msg}"
                if not skip_invalid:
                    raise GainError(text + " (use --skip-invalid to evaluate the other rows)")
                valid[i] = False
                problems.setdefault(i, text)
    return GainTable(tuple(keys), values, valid, problems)


def _bad_value(raw, key):
    if isinstance(raw, bool):
        return "is not a number"
    try:
        v = float(raw)
    except (TypeError, ValueError):
        return "is not a number"
    if not math.isfinite(v):
        return "must be finite"
    if v < 0:
        return "must be >= 0"
    if key == "eps" and v <= 0:
        return "must be > 0 (it divides S)"
    return None


@dataclasses.dataclass
class EvalTask:
    """What a worker needs to run any members of one evaluation (small and picklable)."""

    controller: str
    params: Params
    trajectories: tuple
    dms: tuple
    plant: str
    measurement: str
    sign: str
    start: str
    solver: SolverConfig
    lanes: int
    engine: Engine


def eval_members(task: EvalTask, gain_values: dict, ti, di) -> dict:
    """Run the members (gains ``gain_values[key][j]`` on trajectory ``ti[j]`` at payload
    ``dms[di[j]]``): one block of an evaluation, in-process or as a task on a Dask
    worker; :func:`~biglide_jax.sim.run_members`'s arrays."""
    ctrl = make_controller(task.controller, task.params, task.sign)
    gtype = ctrl.gains_type
    # the batch built on the host (NumPy): no device operation per block
    gains = gtype(**{k: np.asarray(gain_values[k], dtype=float) for k in gtype.KEYS})
    trajs = [paper_trajectory(t) for t in task.trajectories]
    stacked_traj = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trajs)
    traj_b = jax.tree.map(lambda x: x[np.asarray(ti)], stacked_traj)
    plants = make_plants(task.params, task.plant, np.asarray(task.dms, dtype=float)[np.asarray(di)],
                         measurement=task.measurement)
    return run_members(plants, ctrl, gains, traj_b, engine=task.engine, lanes=task.lanes,
                       start=task.start, solver=task.solver)


CLUSTER_CHUNK = 1024  # members per block (a Dask task, or a step of the progress in-process)


def evaluate(controller: str, table: GainTable, *, trajectories=("T1", "T2", "T3", "T4"),
             dms=(0.0, 0.816), params: Params | None = None, plant: str = "elastic",
             measurement: str = "link", sign: str = "tanh", start: str = "equilibrium",
             solver: SolverConfig = SolverConfig(), lanes: int = 64, engine="fast",
             progress=None, scheduler=None, workers: int | None = None,
             chunk: int = CLUSTER_CHUNK) -> pd.DataFrame:
    """Every valid gain row x trajectory x payload in chunked, sharded, batched calls, on
    ``engine`` (:func:`~biglide_jax.sim.run_members`: "fast", fixed steps verified per
    member against the accuracy contract, or "adaptive"; ``solver`` and ``lanes`` are the
    adaptive path's).

    Returns a DataFrame with one row per (gain row, trajectory, dm), in that order:
    ``gain_id`` (int), ``trajectory`` (str), ``dm`` (float), the gains ``KEY_x, KEY_y``,
    the criteria (float; ``inf`` when the run failed, NaN when skipped), ``stable``
    (bool), ``failure`` (str; ``skipped`` for an invalid gain row) and ``engine`` (str: the
    verified fixed step, e.g. "fixed 2 ms", or "adaptive"; "" when skipped). ``frame.attrs``
    holds ``seconds``, ``rollouts`` and ``marginal_rollouts_per_s``.

    The members run in blocks of ``chunk``, two at once after the first
    (:func:`~biglide_jax.sim._workers.overlapped`: the devices stay busy while a block is
    on the host or refines a few members on one device); the marginal rate is that of the
    blocks after the first (which pays for compilation), NaN with one block. ``scheduler`` (a Dask
    scheduler's address, or a ``distributed.Client``) or ``workers`` (a local cluster of
    that many processes) runs the blocks on a Dask cluster, one task each; the table is
    the same, value for value.
    """
    on_cluster = check_cluster_options(scheduler, workers)
    if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
        raise ConfigError(f"chunk {chunk!r} must be a positive integer (members per cluster task)")
    params = paper_params() if params is None else params
    ctrl = make_controller(controller, params, sign)
    gtype = ctrl.gains_type
    for t in trajectories:
        paper_trajectory(t)
    task = EvalTask(controller, params, tuple(trajectories), tuple(float(d) for d in dms), plant,
                    measurement, sign, start, solver, int(lanes), as_engine(engine))
    rows_idx = np.flatnonzero(table.valid)
    members = [(i, t, d) for i in rows_idx for t in range(len(trajectories)) for d in range(len(dms))]
    n = len(members)
    gi = np.array([m[0] for m in members], dtype=int)
    ti = np.array([m[1] for m in members], dtype=int)
    di = np.array([m[2] for m in members], dtype=int)
    values = {k: table.values[k][gi] for k in gtype.KEYS}

    t0 = time.perf_counter()
    timer = _Timer(progress)
    out = None
    # Blocks of ``chunk`` members: a cluster's tasks, or in-process the steps of the
    # progress bar and of the marginal rate (a member's result is the same in any block).
    blocks = [(lo, min(lo + chunk, n)) for lo in range(0, n, chunk)]
    args = [(task, {k: v[lo:hi] for k, v in values.items()}, ti[lo:hi], di[lo:hi]) for lo, hi in blocks]
    parts = [None] * len(blocks)
    if n and on_cluster:
        with cluster_client(scheduler, workers, say=_say) as client:
            for b, res in map_chunks(client, eval_members, args, name="eval-chunk"):
                parts[b] = res
                timer.update(blocks[b][1] - blocks[b][0])
    elif n:
        for b, res in overlapped(eval_members, args):
            parts[b] = res
            timer.update(blocks[b][1] - blocks[b][0])
    if n:
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    labels = engine_labels(engine, out["engine"], out["float32"]) if n else []
    seconds = time.perf_counter() - t0

    result_rows = []
    by_member = {m: j for j, m in enumerate(members)}
    for i in range(table.n_rows):
        for t, tname in enumerate(trajectories):
            for d, dm in enumerate(dms):
                row = dict(gain_id=i, trajectory=tname, dm=float(dm))
                for k in gtype.KEYS:
                    for j, a in enumerate(AXES):
                        row[f"{k}_{a}"] = float(table.values[k][i, j])
                if not table.valid[i]:
                    row.update(iae_x=math.nan, iae_y=math.nan, isv_1=math.nan, isv_2=math.nan,
                               stable=False, failure="skipped", engine="")
                else:
                    j = by_member[(i, t, d)]
                    code = int(out["failure"][j])
                    ok = code == 0
                    val = lambda v: float(v) if ok else math.inf
                    row.update(iae_x=val(out["iae"][j, 0]), iae_y=val(out["iae"][j, 1]),
                               isv_1=val(out["isv"][j, 0]), isv_2=val(out["isv"][j, 1]),
                               stable=ok, failure=failure_reason(code), engine=labels[j])
                result_rows.append(row)
    types = {"gain_id": "int64", "trajectory": "str", "dm": "float64",
             **{c: "float64" for c in gain_columns(gtype.KEYS)}, **CRITERIA_TYPES, "engine": "str"}
    return typed_frame(result_rows, types, dict(seconds=seconds, rollouts=n,
                                                marginal_rollouts_per_s=timer.marginal_rate()))


class _Timer:
    """Progress relay that also measures the marginal rate (chunks after the first)."""

    def __init__(self, progress):
        self.progress = progress
        self.marks = []

    def update(self, k):
        self.marks.append((time.perf_counter(), k))
        if self.progress is not None:
            self.progress.update(k)

    def marginal_rate(self):
        if len(self.marks) < 2:
            return math.nan
        (t0, _), rest = self.marks[0], self.marks[1:]
        dt = rest[-1][0] - t0
        return sum(k for _, k in rest) / dt if dt > 0 else math.nan


def _say(line: str):
    """A one-line notice to the user, on stderr (above the progress bar, if any)."""
    tqdm.write(f"eval: {line}", file=sys.stderr)
