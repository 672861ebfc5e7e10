#!/usr/bin/env python
"""Tune every controller of ``tuning/configs/`` (default: smc-bs, smc, ctc, pid-joint on
the elastic and the rigid plant) into ``results/tune/<config name>/``.

    python tuning/tune_all.py                      # all configs, default options
    python tuning/tune_all.py configs/smc-bs-rigid.json --steps 100
    biglide reproduce --tuned results/tune          # (once wired) adds them to the paper's comparison

A config is a JSON object of ``biglide_jax.tuning.TuneConfig`` fields (``controller``,
``plant``, ``steps``, ``objective``, ``strict``, ...); anything not given takes the
``biglide tune`` default. An interrupted run resumes from its checkpoint when started
again. The last stdout line is a JSON list of one summary per config.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import biglide_jax.tuning as tu
from biglide_jax.io import jsonable

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("configs", nargs="*", help="config files (default: tuning/configs/*.json)")
    ap.add_argument("--out", default="results/tune", help="parent directory of the outputs")
    ap.add_argument("--steps", type=int, help="override the number of steps of every config")
    ap.add_argument("--no-compare", action="store_true", help="skip the black-box comparison")
    ap.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    args = ap.parse_args(argv)
    files = [pathlib.Path(c) for c in args.configs] or sorted((HERE / "configs").glob("*.json"))
    fields = {f.name for f in dataclasses.fields(tu.TuneConfig)}
    summaries = []
    for f in files:
        data = json.loads(f.read_text())
        unknown = sorted(set(data) - fields)
        if unknown:
            sys.exit(f"{f}: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(sorted(fields))}")
        if "scenarios" in data:
            data["scenarios"] = tuple(tuple(s) for s in data["scenarios"])
        if args.steps is not None:
            data["steps"] = args.steps
        if args.no_compare:
            data["compare"] = False
        cfg = tu.TuneConfig(**data).check()
        out = pathlib.Path(args.out) / f.stem
        t0 = time.perf_counter()
        print(f"== {f.stem} -> {out}", file=sys.stderr)
        res = tu.run_tune(cfg, out, resume=not args.fresh, log=lambda m: print(m, file=sys.stderr))
        tg = res["targets"]
        summaries.append(dict(config=f.stem, out=str(out), objective=res["objective"],
                              baseline_objective=res["baseline_objective"], stable=res["stable"],
                              baseline_stable=res["baseline_stable"], n=res["n_scenarios"],
                              iae_ratio=tg.get("iae_ratio"), isv_ratio=tg.get("isv_ratio"),
                              capacity_baseline=tg.get("capacity_baseline"),
                              capacity_tuned=tg.get("capacity_tuned"),
                              gradient_lowest=tg.get("gradient_lowest"), rollouts=res["rollouts"],
                              seconds=round(time.perf_counter() - t0, 1), gains=res["gains"]))
        print(json.dumps(summaries[-1]), file=sys.stderr)
    print(json.dumps(jsonable(summaries)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
