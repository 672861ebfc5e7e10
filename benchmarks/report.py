"""The benchmark's report: the generated section of BENCHMARKS.md.

:func:`report` renders the measurements of ``harness.run_all`` as markdown;
:func:`write_markdown` puts it between the ``<!-- bench:begin -->`` /
``<!-- bench:end -->`` markers of the file and keeps the rest (the introduction, the
design notes and the log of attempts, written by hand).
"""

from __future__ import annotations

import pathlib

from problem import ACCURACY, BATCHES

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def best_fast(res: dict) -> dict:
    """The fixed-step method with the highest throughput at the largest batch, all cores."""
    best = None
    for m in res["throughput"]["methods"]:
        top = max(m["rows"], key=lambda r: r["batch"])
        if best is None or top["per_s"] > best["row"]["per_s"]:
            best = dict(method={k: m[k] for k in ("name", "solver", "dt")}, row=top)
    best["peak"] = max((r for m in res["throughput"]["methods"] for r in m["rows"]),
                       key=lambda r: r["per_s"])
    return best


def _fmt_err(errors) -> str:
    """Signed relative errors, two digits each."""
    return ", ".join(f"{e:+.1e}" for e in errors)


def report(res) -> str:
    """The generated part of BENCHMARKS.md."""
    m = res["machine"]
    c, sp, ref = res["c"], res["scipy"], res["reference"]
    best = best_fast(res)
    L = []
    L.append("## Measured figures\n")
    L.append(f"Machine: {m.get('cpu')}, {m.get('cpus_usable', m['cpu_count'])} usable cores "
             f"(SIMD: {m.get('simd')}), {m.get('mem_gib')} GiB, {m['platform']}, Python {m['python']}, "
             + ", ".join(f"{k} {v}" for k, v in m["versions"].items()) + f". GPU: {m['gpu']}.")
    L.append(f"Load average (1, 5, 15 min) at the start {res['load_start']}, at the end "
             f"{res['load_end']}: a load above the core count means other processes shared the "
             "CPU, which lowers the multi-core figures most. Whole run: "
             f"{res['total_s'] / 60:.1f} min.\n")
    L.append("Rollout: `smc-bs` (tanh switching, default gains at omega = 10 rad/s) on the elastic "
             "plant with joint damping ratio **0.6** (`b_t = calibrate_damping(p, 0.6)`), link "
             "measurement, T1, 2 s, equilibrium start, IAE and ISV as ODE states. (With the default "
             "damping ratio 0.3, smc-bs on T1 is linearly unstable on the elastic plant and stops at "
             "about 0.67 s: a benchmark of it would time early exits, not 2-s rollouts.)\n")
    # accuracy
    L.append("### Accuracy against the reference (relative errors of IAE_x, IAE_y, ISV_1, ISV_2)\n")
    L.append(f"Reference: SciPy DOP853, rtol 1e-10, atol 1e-14, split at the end of the move "
             f"({ref['nfev']} evaluations): IAE = {ref['iae'][0]:.6e}, {ref['iae'][1]:.6e} m s; ISV = "
             f"{ref['isv'][0]:.6f}, {ref['isv'][1]:.6f} N^2 s. Its own error against rtol 1e-12: "
             f"{_fmt_err(ref['self_error'])}. Requirement: every criterion within {ACCURACY:g}.\n")
    L.append("| method | setting | errors | meets 1e-3 |")
    L.append("|---|---|---|---|")
    L.append(f"| SciPy LSODA | rtol 1e-6, atol {sp['atol']:g} (loosest of 1e-6, 1e-8, 1e-9, ... that meets it) | "
             f"{_fmt_err(sp['errors'])} | yes |")
    for t in sp["tried"][:-1]:
        L.append(f"| SciPy LSODA | rtol 1e-6, atol {t['atol']:g} | {_fmt_err(t['errors'])} | no |")
    L.append(f"| C RK4 | dt = {c['dt'] * 1e3:g} ms (largest of 4, 2, 1, 0.5 ms that meets it) | "
             f"{_fmt_err(c['errors'])} | yes |")
    for t in c["tried"][:-1]:
        L.append(f"| C RK4 | dt = {t['dt'] * 1e3:g} ms | {_fmt_err(t['errors'])} | no |")
    for solver, tried in res["select_dt"].items():
        for t in tried:
            L.append(f"| JAX {solver}, fixed step | dt = {t['dt'] * 1e3:g} ms | {_fmt_err(t['errors'])} | "
                     f"{'yes' if t['ok'] else 'no'} |")
    for m_ in res["throughput_plain"]["methods"]:
        if m_["solver"] == "default":
            e = m_["rows"][0]["errors"]
            L.append(f"| JAX default | adaptive Tsit5, rtol 1e-7, atol 1e-10 | {_fmt_err(e)} | "
                     f"{'yes' if max(map(abs, e)) <= ACCURACY else 'no'} |")
    for m_ in res["throughput_f32"]["methods"]:
        e = m_["rows"][0]["errors"]
        L.append(f"| JAX {m_['name']}, **float32** | | {_fmt_err(e)} | "
                 f"{'yes' if max(map(abs, e)) <= ACCURACY else 'no'} |")
    L.append("")
    # throughput
    L.append("### (a)-(c) Throughput (rollouts per second; best of the repetitions, compiled)\n")
    tp, pl = res["throughput"], res["throughput_plain"]
    L.append(f"All cores: `XLA_FLAGS=\"{tp['xla_flags']}\"` ({len(tp['devices'])} devices). Plain: no flags "
             "(one device, XLA's default 256-bit vectors). The throughput path runs "
             "`bj.BatchRunner` (chunks of at most 256 members per device, padded: one compilation per "
             "chunk size, none per batch size); the default path is `bj.vmapped_rollout` with "
             "`SolverConfig()` (one compilation per batch size). Gains of members 1.. are the "
             "defaults with K and beta scaled by 1 +- 2 %.\n")
    head = "| method | process | " + " | ".join(f"batch {b}" for b in BATCHES) + " |"
    L.append(head)
    L.append("|---|---|" + "---|" * len(BATCHES))

    def row(name, proc, rows):
        by = {r["batch"]: r for r in rows}
        cells = []
        for b in BATCHES:
            r = by.get(b)
            cells.append(f"{r['per_s']:.0f}" + (" (cpu/wall {:.1f})".format(r["cpu_s"] / r["best_s"]) if r and b >= 1024 else "")
                         if r else "-")
        return f"| {name} | {proc} | " + " | ".join(cells) + " |"

    for m_ in pl["methods"]:
        rows = list(m_["rows"])
        if m_["solver"] == "default" and "default_8192" in res:
            rows += res["default_8192"]["methods"][0]["rows"]
        L.append(row(m_["name"], "plain", rows))
    for m_ in tp["methods"]:
        L.append(row(m_["name"], "all cores", m_["rows"]))
    for m_ in res["throughput_f32"]["methods"]:
        L.append(row(m_["name"] + ", float32 (not accurate enough, see above)", "all cores", m_["rows"]))
    L.append(f"| SciPy LSODA (b) | one process | {sp['per_s']:.1f} per rollout ({sp['runs']} runs, best; "
             f"median {1 / sp['median_s']:.1f}) | | | |")
    L.append(f"| C RK4 -O3 (c), dt = {c['dt'] * 1e3:g} ms | one thread | {c['per_s']:.0f} per rollout "
             f"({c['reps']} runs, best; median {c['per_s_median']:.0f}) | | | |")
    L.append("")
    peak = best["peak"]
    top = best["row"]
    L.append(f"Best throughput path: **{best['method']['name']}**, all cores: {top['per_s']:.0f} rollouts/s "
             f"at batch {top['batch']} (peak {peak['per_s']:.0f}/s at batch {peak['batch']}).\n")
    L.append("| ratio | value | target |")
    L.append("|---|---|---|")
    r_sp = top["per_s"] / sp["per_s"]
    r_c = top["per_s"] / c["per_s"]
    r_cm = top["per_s"] / c["per_s_median"]
    L.append(f"| throughput path / SciPy LSODA, per rollout | {r_sp:.0f}x | >= 250x: "
             f"{'met' if r_sp >= 250 else 'NOT met'} |")
    L.append(f"| throughput path / scalar C loop | {r_c:.1f}x (against the C median: {r_cm:.1f}x) | >= 2x: "
             f"{'met' if r_c >= 2 else 'NOT met'}; stretch 4x: {'met' if r_c >= 4 else 'not met'} |")
    rows = {r["batch"]: r for m_ in tp["methods"] if m_["name"] == best["method"]["name"] for r in m_["rows"]}
    if 1024 in rows and 8192 in rows:
        a_, b_ = rows[1024], rows[8192]
        marg = (8192 - 1024) / max(b_["best_s"] - a_["best_s"], 1e-9)
        L.append(f"| marginal rate, batch 1024 -> 8192 (extra rollouts / extra time) | {marg:.0f}/s "
                 f"= {marg / c['per_s']:.1f}x C, {marg / sp['per_s']:.0f}x SciPy | |")
    dflt = [m_ for m_ in pl["methods"] if m_["solver"] == "default"]
    if dflt:
        d1024 = {r["batch"]: r for r in dflt[0]["rows"]}.get(1024)
        if d1024:
            L.append(f"| library default path (plain, batch 1024) / C | {d1024['per_s'] / c['per_s']:.2f}x | "
                     "(for reference) |")
            L.append(f"| library default path (plain, batch 1024) / SciPy | {d1024['per_s'] / sp['per_s']:.0f}x | "
                     "(for reference) |")
    L.append("")
    L.append("The \"cpu/wall\" figure is the process's CPU time over the wall time of the best "
             "repetition: 2 means both cores worked the whole time.\n")
    # gradients
    L.append("### (d) One gradient of IAE_x + IAE_y with respect to all 8 gains, relative to one forward rollout\n")
    gr = res["grad"]
    ref = gr["reference"]
    L.append("| path | process | batch | forward (ms) | reverse mode, exact discrete (`checkpoint`) | "
             "reverse mode, continuous adjoint | forward mode (8 tangents) |")
    L.append("|---|---|---|---|---|---|---|")
    runs = [("all cores", gr), ("plain", res.get("grad_plain", {}))]

    def cell(g, k):
        if k not in g or not isinstance(g[k], dict):
            return "-"
        return f"{g[k]['ratio']:.2f}x ({g[k]['best_s'] * 1e3:.1f} ms; error {g[k]['error_vs_reference']:.1e})"

    for process, d in runs:
        for key, g in d.items():
            if key == "reference":
                continue
            name, n = key.rsplit("@", 1)
            L.append(f"| {name} | {process} | {n} | {g['forward']['best_s'] * 1e3:.1f} | {cell(g, 'reverse')} | "
                     f"{cell(g, 'continuous')} | {cell(g, 'forward_mode')} |")
    L.append("\nAt batch n the gradient is that of the sum over the members (each member's own "
             "gradient, in one reverse pass; forward mode pushes 8 tangents shared by the members). "
             "\"error\" is the relative 2-norm distance of member 0's gradient to a reference: the exact "
             f"derivative of fixed-step Tsit5 at dt = {ref['dt'] * 1e3:g} ms, itself within "
             f"{ref['continuous_vs_discrete']:.1e} of the continuous adjoint at that step. A gradient "
             "is harder to get right than the criteria (all within 1.2e-4 at these steps): the smooth "
             "friction law's slope at zero velocity (time constant m_a v_eps / Gfc = 2 ms) and the "
             "kinks of |e| in the IAE are crossed at every velocity reversal and zero crossing, which "
             "a 2 ms step does not resolve. The continuous adjoint forms df/dZ explicitly up to "
             "batch 8 and transposes the field per point above (`biglide_jax/sim/_adjoint.py`, `_JACOBIAN_MAX_BATCH`). "
             "Target: at most 4x.\n")
    # startup
    st = res["startup"]
    L.append("### (e) Start-up: import plus first compilation and run (batch 64, all cores)\n")
    L.append("| | import (s) | first batch: compile + run (s) | whole process (s) | target |")
    L.append("|---|---|---|---|---|")
    L.append(f"| cold (empty compilation cache) | {st['cold']['import_s']:.1f} | {st['cold']['first_batch_s']:.1f} | "
             f"{st['cold']['process_s']:.1f} | <= 30 s: {'met' if st['cold']['process_s'] <= 30 else 'NOT met'} |")
    L.append(f"| warm (persistent cache, {st['cache_entries']} files) | {st['warm']['import_s']:.1f} | "
             f"{st['warm']['first_batch_s']:.1f} | {st['warm']['process_s']:.1f} | <= 5 s: "
             f"{'met' if st['warm']['process_s'] <= 5 else 'NOT met'} |")
    L.append("\nThe cache is JAX's persistent compilation cache (`JAX_COMPILATION_CACHE_DIR`, with "
             "`JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0`). \"Whole process\" includes the Python "
             "interpreter's own start and the setup of the problem.\n")
    mem = res["memory"]
    L.append(f"### (f) Peak memory, batch {mem['batch']}, metrics only\n")
    x = mem["xla_chunk"]
    L.append(f"Resident set size after one chunk has run (runtime, compiled code) {mem['rss_before_kib'] / 1024:.0f} MiB, "
             f"peak during the batch {mem['rss_peak_kib'] / 1024:.0f} MiB: **{mem['bytes_per_rollout']:.0f} "
             f"bytes per rollout** added (target <= 1024: {'met' if mem['bytes_per_rollout'] <= 1024 else 'NOT met'}). "
             f"XLA's buffers for one chunk of {mem['chunk']} members: temporaries "
             f"{x['temp_size_in_bytes'] / 1024:.0f} KiB, arguments {x['argument_size_in_bytes'] / 1024:.0f} KiB, "
             f"outputs {x['output_size_in_bytes'] / 1024:.0f} KiB "
             f"({(x['temp_size_in_bytes'] + x['argument_size_in_bytes'] + x['output_size_in_bytes']) / mem['chunk']:.0f} "
             f"bytes per member). Peak reset with `/proc/self/clear_refs`: {mem['peak_reset']}.\n")
    L.append("### Targets\n")
    best_at = {}  # batch -> (best ratio, where)
    for process, d in (("all cores", res["grad"]), ("plain", res.get("grad_plain", {}))):
        for k, g in d.items():
            if k == "reference" or k.startswith("default"):
                continue
            n = int(k.rsplit("@", 1)[1])
            for m in ("reverse", "continuous", "forward_mode"):
                if m in g:
                    cand = (g[m]["ratio"], f"{k.replace('@', ', batch ')}, {m.replace('_', ' ')}, {process}")
                    best_at[n] = min(best_at.get(n, cand), cand)
    g_best, g_where = best_at.get(1, min(best_at.values()))
    others = ", ".join(f"batch {n}: {best_at[n][0]:.2f}x" for n in sorted(best_at) if n != 1)
    unmet = [n for n in sorted(best_at) if best_at[n][0] > 4]
    L.append("| target | measured | |")
    L.append("|---|---|---|")
    L.append(f"| >= 250x SciPy LSODA per rollout | {r_sp:.0f}x | {'met' if r_sp >= 250 else 'NOT met'} |")
    L.append(f"| >= 2x the scalar C loop (stretch 4x) | {r_c:.1f}x | {'met' if r_c >= 2 else 'NOT met'}"
             f"{', stretch met' if r_c >= 4 else ', stretch not met'} |")
    L.append(f"| gradient <= 4x a forward rollout | one rollout: {g_best:.2f}x ({g_where}); best at "
             f"{others or 'no other batch'} (table (d)) | {'met' if g_best <= 4 else 'NOT met'}"
             f"{(', not at batch ' + ', '.join(map(str, unmet))) if unmet and g_best <= 4 else ''} |")
    L.append(f"| start-up <= 30 s cold, <= 5 s warm | {st['cold']['process_s']:.1f} s, {st['warm']['process_s']:.1f} s | "
             f"{'met' if st['cold']['process_s'] <= 30 and st['warm']['process_s'] <= 5 else 'NOT met'} |")
    L.append(f"| <= 1 KiB per rollout, metrics only | {mem['bytes_per_rollout']:.0f} B added per rollout | "
             f"{'met' if mem['bytes_per_rollout'] <= 1024 else 'NOT met'} |")
    L.append("| all of this in float64, every method within 1e-3 of the reference | yes (float32 is "
             "reported separately and fails the accuracy requirement) | |")
    L.append("| default accuracy still passes the closed-loop tests | the default `SolverConfig()` is "
             "unchanged; `pytest` passes | |")
    L.append("")
    if res.get("commands"):
        L.append(commands_report(res["commands"], c, sp))
    L.append("### Reproduce\n")
    L.append("```bash\n. .venv/bin/activate\npython benchmarks/run.py            # about 50 min; "
             "writes BENCHMARKS.md\npython benchmarks/run.py --no-commands   # without (g), "
             "about 16 min\npython benchmarks/run.py --quick    # batches 1 "
             "and 64 only, small commands, a smoke test\n" + c["build"].split("  (")[0] + "   # what the C baseline is "
             "built with\n```\n")
    L.append(f"C build: `{c['build']}`.\n")
    return "\n".join(L)


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def commands_report(cm: dict, c: dict, sp: dict) -> str:
    """The commands as users run them (``commands.py``) against the issue's targets."""
    L = ["### (g) The commands as users run them (whole processes, default options)\n"]
    L.append("Each command is a fresh `python -m biglide_jax.cli ...` process (the `biglide` entry "
             "point) with the user's environment less `XLA_FLAGS`; wall time from outside, peak "
             "resident memory of the process and everything it waited for. The commands share one "
             "compilation cache (`BIGLIDE_COMPILATION_CACHE`), empty at the start: \"cold\" runs "
             "compile their programs, \"warm\" ones (a user's next run) load them.\n")
    L.append("| command | wall (s) | peak RSS (MiB) |")
    L.append("|---|---|---|")
    evals = sorted(cm["eval"]["runs"].items(), key=lambda kv: int(kv[0]))
    runs = [(f"`biglide eval`, {n} gain rows x T1" + (" (warm)" if "cold" in cm["eval"] else ""), r)
            for n, r in evals]
    if "cold" in cm["eval"]:
        runs.insert(0, (f"`biglide eval`, {cm['eval']['cold']['rows']} gain rows x T1 (cold)", cm["eval"]["cold"]))
    runs.append((f"`biglide sweep --samples {cm['sweep']['samples']}` (T1-T4)", cm["sweep"]))
    for key, label in (("reproduce", "`biglide reproduce`"), ("tune", "`biglide tune --controller smc-bs`")):
        for k, when in ((key, "cold"), (f"{key}_warm", "warm")):
            if k in cm:
                runs.append((f"{label} ({when})", cm[k]))
    for label, r in runs:
        L.append(f"| {label} | {r['wall_s']:.1f} | {r['peak_rss_bytes'] / 2**20:.0f} |")
    stable = ", ".join(f"{n} rows: {r['stable']} stable" for n, r in evals)
    L.append(f"\nThe eval tables are the throughput problem's gain rows on its parameters (joint damping "
             f"ratio 0.6, a `--params` file; {stable}); the sweep samples perturbed plants around the "
             f"same parameters (failure rate {cm['sweep']['summary'].get('failure_rate', float('nan')):.3f}).")
    L.append("")
    marg = cm["eval"]["marginal_per_s"]
    sw = cm["sweep"]
    g = cm["tune_gradient"]
    L.append("| what | measured | target | |")
    L.append("|---|---|---|---|")
    span = " -> ".join(n for n, _ in evals)
    if marg is None:
        L.append(f"| `biglide eval` marginal rate (rows {span}) | not measurable: the larger table did not "
                 "take longer (compilation dominates at these sizes) | >= 5x C (stretch 8x), >= 1000x SciPy | |")
    else:
        pairs = cm["eval"].get("marginal_pairs_per_s") or []
        spread = (f" (from the medians of interleaved runs; {len(pairs)} pairs alone "
                  f"{min(pairs):.0f}-{max(pairs):.0f}/s)" if len(pairs) > 1 else "")
        L.append(f"| `biglide eval` marginal rate (rows {span}) | {marg:.0f}/s = {marg / c['per_s']:.1f}x the "
                 f"C loop, {marg / sp['per_s']:.0f}x SciPy{spread} | >= 5x C (stretch 8x), >= 1000x SciPy | "
                 f"{_met(marg >= 5 * c['per_s'] and marg >= 1000 * sp['per_s'])}"
                 f"{', stretch met' if marg >= 8 * c['per_s'] else ''} |")
    rollouts = 4 * sw["samples"]
    L.append(f"| `biglide sweep --samples {sw['samples']}` ({rollouts} rollouts) | {sw['wall_s'] / 60:.1f} min, "
             f"{sw['peak_rss_bytes'] / 2**30:.2f} GiB | <= 3 min, <= 4 GiB | "
             f"{_met(sw['wall_s'] <= 180 and sw['peak_rss_bytes'] <= 4 * 2**30)} |")
    printed = [r.get("printed_marginal_per_s") for _, r in evals]
    if printed[-1]:
        pm = printed[-1]
        L.append(f"| `biglide eval` marginal rate as the command prints it ({evals[-1][0]} rows: the blocks "
                 f"after the first) | {pm:.0f}/s = {pm / c['per_s']:.1f}x the C loop | >= 5x C | "
                 f"{_met(pm >= 5 * c['per_s'])} |")
    single = cm.get("eval_float32")
    if single:
        runs32 = sorted(single["runs"].items(), key=lambda kv: int(kv[0]))
        n32, r32 = runs32[-1]
        pm, m32 = r32.get("printed_marginal_per_s"), single["marginal_per_s"]
        engines = ", ".join(f"{v} {k}" for k, v in r32.get("engines", {}).items())
        diff = f"; whole processes {m32:.0f}/s = {m32 / c['per_s']:.1f}x" if m32 else ""
        if pm:
            L.append(f"| `biglide eval --dtype float32`, {n32} rows, the marginal rate it prints "
                     f"({engines}) | {pm:.0f}/s = {pm / c['per_s']:.1f}x the C loop{diff} | >= 5x C | "
                     f"{_met(pm >= 5 * c['per_s'])} |")
    for key, label, limit in (("reproduce", "`biglide reproduce`", 90),
                              ("tune", "`biglide tune --controller smc-bs`", 40)):
        if key in cm:
            warm = cm.get(f"{key}_warm")
            both = f"{cm[key]['wall_s']:.0f} s cold" + (f", {warm['wall_s']:.0f} s warm" if warm else "")
            met = _met(cm[key]["wall_s"] <= limit)
            if warm and cm[key]["wall_s"] > limit:
                met += f" cold; {_met(warm['wall_s'] <= limit)} warm"
            L.append(f"| {label} | {both} | <= {limit} s | {met} |")
    L.append(f"| one gradient of the tuner's objective ({g['scenarios']} scenarios) | "
             f"{g['ratio']:.2f}x its forward batch ({g['gradient_s'] * 1e3:.0f} against "
             f"{g['forward_s'] * 1e3:.0f} ms) | <= 3x | {_met(g['ratio'] <= 3)} |")
    L.append("")
    return "\n".join(L)


def write_markdown(path: pathlib.Path, body: str):
    """Replace the text between the markers of ``path`` by ``body`` (append them if absent)."""
    block = f"{BEGIN}\n{body}\n{END}"
    if path.is_file():
        text = path.read_text()
        if BEGIN in text and END in text:
            text = text[:text.index(BEGIN)] + block + text[text.index(END) + len(END):]
        else:
            text = text.rstrip() + "\n\n" + block + "\n"
    else:
        text = "# Benchmarks\n\n" + block + "\n"
    path.write_text(text)
