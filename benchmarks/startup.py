"""Start-up probe: import plus first compilation and run of a batch, in a fresh interpreter.

``python benchmarks/startup.py CONFIG_JSON`` prints ``BENCH-RESULT {json}`` with the
import time of ``biglide_jax`` and the time of the first batch (compile + run). The
clock starts before the imports because the imports are what it measures.
"""

import time

T0 = time.perf_counter()

import json  # noqa: E402
import sys  # noqa: E402

import biglide_jax as bj  # noqa: E402

T_IMPORT = time.perf_counter() - T0

from problem import gain_batch, problem, solver_config  # noqa: E402


def main(argv) -> int:
    cfg = json.loads(argv[0])
    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    t1 = time.perf_counter()
    runner = bj.BatchRunner(ctrl, solver=solver_config(cfg["method"]))
    out = runner(plant, gain_batch(gains, cfg["batch"]), traj)
    t_first = time.perf_counter() - t1
    print("BENCH-RESULT " + json.dumps(dict(import_s=T_IMPORT, first_batch_s=t_first,
                                            failures=int((out["failure"] != 0).sum()))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
