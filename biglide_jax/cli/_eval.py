"""``biglide eval``: a table of gain sets over trajectories x payloads, in batched calls."""

from __future__ import annotations

import math
import pathlib
import sys

import pandas as pd
from tqdm.auto import tqdm

from .._errors import ConfigError
from ..io._files import output_error
from ..studies._eval import CLUSTER_CHUNK, evaluate, parse_gain_table, read_table
from ..studies._simulate import check_payload
from ..trajectories._trajectories import paper_trajectory
from ._args import (
    ExamplesFormatter, add_cluster_options, add_controller_option, add_engine_options, add_plant_options,
    add_progress_option, add_sign_option, engine_arg, load_params_arg, positive_int,
)

TABLE_FORMATS = (".csv", ".parquet")


def add_parser(sub, parents):
    sp = sub.add_parser(
        "eval", parents=parents, help="evaluate a table of gain sets over trajectories x payloads",
        description="Evaluate every row of a gain table (CSV or Parquet; one column per gain key, "
                    "'k' for both axes or 'k_x', 'k_y' per axis) on every trajectory and payload in "
                    "batched, chunked, vmapped calls. The whole file is validated first.",
        epilog="examples:\n  biglide eval --controller smc-bs --gains gains.csv --out results.csv\n"
               "  biglide eval --controller smc-bs --gains gains.csv --workers 4 --out results.csv\n"
               "  biglide eval --controller smc-bs --gains gains.csv --scheduler tcp://HOST:8786 "
               "--out results.csv",
        formatter_class=ExamplesFormatter,
    )
    add_controller_option(sp, default=None)
    sp.add_argument("--gains", required=True, metavar="FILE", help="gain table, .csv or .parquet")
    sp.add_argument("--trajectories", default="T1,T2,T3,T4", help="comma list (default T1,T2,T3,T4)")
    sp.add_argument("--dm", default="0,0.816", help="comma list of payloads in kg (default 0,0.816)")
    add_plant_options(sp, friction=False)
    add_sign_option(sp)
    sp.add_argument("--lanes", type=int, default=64,
                    help="adaptive path: lanes per device per vmapped call, all but the last 8 of them "
                         "rollouts (default 64; results are identical for any number of devices at "
                         "the same --lanes)")
    sp.add_argument("--skip-invalid", action="store_true", help="evaluate the valid rows, mark the others")
    add_engine_options(sp)
    add_progress_option(sp)
    add_cluster_options(sp, "block of --chunk rollouts")
    sp.add_argument("--chunk", type=positive_int, default=CLUSTER_CHUNK, metavar="N",
                    help=f"rollouts per block (default {CLUSTER_CHUNK}): one cluster task each with "
                         "--scheduler/--workers; in-process, the steps of the progress bar and of the "
                         "marginal rate (the results do not depend on it)")
    sp.add_argument("--out", required=True, metavar="FILE", help="results, .csv or .parquet")
    sp.set_defaults(func=cmd_eval)
    return sp


def _check_out(path) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.suffix.lower() not in TABLE_FORMATS:
        raise ConfigError(f"--out {str(path)!r}: unknown format {path.suffix!r}; allowed: {', '.join(TABLE_FORMATS)}")
    return path


def write_table(frame, path):
    """A result table (DataFrame or rows) as .csv or .parquet, by the suffix of ``path``."""
    path = _check_out(path)
    frame = pd.DataFrame(frame)
    try:
        if path.suffix.lower() == ".parquet":
            frame.to_parquet(path, index=False)
        else:
            frame.to_csv(path, index=False)
    except OSError as err:
        raise output_error(path, err) from None


def cmd_eval(args) -> int:
    p = load_params_arg(args)
    _check_out(args.out)  # before the rollouts: a bad suffix would otherwise fail after them
    table = parse_gain_table(read_table(args.gains), args.controller, skip_invalid=args.skip_invalid,
                             source=f"gains file {args.gains!r}")
    for msg in table.problems.values():
        print(f"skipped: {msg}", file=sys.stderr)
    trajs = [t.strip().upper() for t in args.trajectories.split(",") if t.strip()]
    for t in trajs:
        paper_trajectory(t)
    dms = [check_payload(v) for v in args.dm.split(",")]
    n = int(table.valid.sum()) * len(trajs) * len(dms)
    bar = tqdm(total=n, desc=f"eval {args.controller}", unit="rollout", disable=args.no_progress)
    res = evaluate(args.controller, table, trajectories=trajs, dms=dms, params=p, plant=args.plant,
                   measurement=args.measure, sign=args.sign, lanes=args.lanes, progress=bar,
                   engine=engine_arg(args), scheduler=args.scheduler, workers=args.workers,
                   chunk=args.chunk)
    bar.close()
    write_table(res, args.out)
    info = res.attrs
    rate = info["marginal_rollouts_per_s"]
    rate = (f"marginal throughput {rate:.0f} rollouts/s (blocks after the first)" if math.isfinite(rate)
            else "one block: no marginal throughput (compilation included)")
    print(f"wrote {len(res)} rows to {args.out} ({info['rollouts']} rollouts, {int(res['stable'].sum())} "
          f"stable, {int((~table.valid).sum())} gain rows skipped) in {info['seconds']:.1f} s; {rate}")
    return 0
