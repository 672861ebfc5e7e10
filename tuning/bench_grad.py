#!/usr/bin/env python
"""Cost of one gradient of the tuning objective relative to one batch of forward rollouts.

    python tuning/bench_grad.py                        # smc-bs on both plants
    python tuning/bench_grad.py --controllers smc-bs ctc --plants rigid

For each controller and plant: the compiled wall time of the forward rollouts of the
default scenario set (8), of a forward-mode gradient (``jax.jacfwd``, one JVP per raw
parameter, diffrax ``ForwardMode``) and of a reverse-mode gradient (``jax.grad``,
diffrax's checkpointed adjoint), medians of ``--repeats``; the ratios are what
``biglide tune --grad-mode auto`` measures once to choose. Prints a markdown table;
the last stdout line is the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys

import biglide_jax.tuning as tu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", nargs="+", default=["smc-bs"])
    ap.add_argument("--plants", nargs="+", default=["elastic", "rigid"])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    rows = []
    for c in args.controllers:
        for p in args.plants:
            pr = tu.build_problem(tu.TuneConfig(controller=c, plant=p))
            t = tu.measure_costs(pr, pr.raw0, repeats=args.repeats)
            rows.append(dict(controller=c, plant=p, raw_parameters=pr.param.size, **t))
            print(json.dumps(rows[-1]), file=sys.stderr)
    print("| controller | plant | raw parameters | 8 forward rollouts (ms) | forward-mode gradient (ms, x) | "
          "reverse-mode gradient (ms, x) | compile fwd / rev (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['controller']} | {r['plant']} | {r['raw_parameters']} | {r['forward_rollout_s'] * 1e3:.1f} | "
              f"{r['forward_grad_s'] * 1e3:.0f} ({r['forward_ratio']:.1f} x) | "
              f"{r['reverse_grad_s'] * 1e3:.0f} ({r['reverse_ratio']:.1f} x) | "
              f"{r['forward_compile_s']:.0f} / {r['reverse_compile_s']:.0f} |")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
