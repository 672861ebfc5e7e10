"""`biglide eval` against the scalar C loop, interleaved, as ratios round by round.

On these shared machines the C loop (one thread) and the two-device eval move apart from
one hour to the next (BENCHMARKS.md, log rows 89 and 92), so a ratio taken from figures
measured minutes apart, as ``run.py``'s are, can land on either side of the eval's 5x
target. Here each round measures both within seconds of each other: the C loop of
``rollout.c`` at the step ``run.py`` chooses for it (``baselines.c_step``, against the
same DOP853 reference; best of ``--c-reps`` repetitions), then a fresh ``biglide eval``
of the benchmark's 8,192 gain rows x T1 (``commands.eval_argv``, on a compilation cache
filled by a first run), whose printed marginal rate is taken.

    python benchmarks/eval_vs_c.py --rounds 8

Prints one JSON line per round and the sorted ratios; needs ``gcc``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import tempfile

import biglide_jax as bj
from baselines import build_c, c_step, reference, run_c
from commands import _gain_table, _params_file, _printed_rate, eval_argv, timed
from problem import ZETA


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=6, help="interleaved rounds (default 6)")
    ap.add_argument("--rows", type=int, default=8192, help="gain rows of each eval (default 8192)")
    ap.add_argument("--c-reps", type=int, default=200,
                    help="C loop repetitions per round, the best kept (default 200)")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.rows < 1 or args.c_reps < 1:
        ap.error("--rounds, --rows and --c-reps must be positive")
    b_t = bj.calibrate_damping(bj.paper_params(), ZETA)
    ref = reference(b_t)
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        exe, _ = build_c(tmp)
        dt, _ = c_step(exe, b_t, ref)
        if dt is None:
            raise RuntimeError("the C loop meets the accuracy at none of the candidate steps")
        params, table, cache = tmp / "params.json", tmp / "gains.csv", tmp / "xla-cache"
        _params_file(params, b_t)
        _gain_table(table, args.rows)
        argv_eval = eval_argv(table, params, tmp / "eval.csv")
        timed(argv_eval, cache=cache, cwd=tmp)  # fills the cache: the rounds load, not compile
        for _ in range(args.rounds):
            c = 1.0 / run_c(exe, b_t, ref["x0"], dt, args.c_reps)["best_s"]
            printed = _printed_rate(timed(argv_eval, cache=cache, cwd=tmp)["stdout"])
            if printed is None:
                raise RuntimeError("biglide eval printed no marginal rate (too few rows?)")
            rounds.append(dict(c_per_s=c, eval_per_s=printed, ratio=printed / c))
            print(json.dumps(rounds[-1]), flush=True)
    ratios = sorted(r["ratio"] for r in rounds)
    print(f"eval / C loop, {len(ratios)} rounds: " + ", ".join(f"{r:.2f}" for r in ratios)
          + f" (median {statistics.median(ratios):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
