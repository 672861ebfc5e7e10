"""Monte Carlo robustness sweeps over perturbed plants: sampled, chunked, resumable.

Sample ``i`` of a sweep draws its perturbations from ``fold_in(PRNGKey(seed), i)``
alone, and every rollout is computed elementwise, so the results do not depend on the
chunk size, the number of devices or on where a run was interrupted. Each finished
chunk is written atomically to ``DIR/chunks/``; a rerun of the same command skips the
chunks already there; ``DIR/manifest.json`` records the command and configuration, and
a rerun with a different one is refused.

Default perturbations (uniform, relative half-widths; :data:`DEFAULT_CONFIG`): masses
(m, m1, m2, ms1, ms2, J1, J2, m_a) +-10 %, payload in [0, 0.816] kg, joint stiffness
k_t +-20 %, friction (Gfs and Gfc by one factor, so Gfc <= Gfs holds; b by another)
+-30 %, joint damping b_t +-30 %; optional encoder quantisation and sensor noise.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import time

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
    import tomli as tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .._errors import ConfigError
from ..controllers import make_controller
from ..io._json import jsonable as _jsonable
from ..io._plotting import check_format, new_figure, save_figure
from ..model._params import PARAM_NAMES, Params, paper_params
from ..plants import SensedPlant
from ..sim._engine import as_engine, engine_labels, run_members
from ..sim._closedloop import failure_reason
from ..trajectories._trajectories import PAPER_TRAJECTORIES, paper_trajectory
from ._simulate import make_gains, make_plant

DEFAULT_CONFIG = {
    "masses": 0.10,
    "payload": [0.0, 0.816],
    "stiffness": 0.20,
    "friction": 0.30,
    "damping": 0.30,
    "quantization": 0.0,
    "noise": 0.0,
    "noise_rate": 1000.0,
    "trajectories": ["T1", "T2", "T3", "T4"],
    "plant": "elastic",
    "measurement": "link",
    "omega": 10.0,
    "chunk": 256,
}
CONFIG_HELP = {
    "masses": "relative half-width of the uniform perturbation of m, m1, m2, ms1, ms2, J1, J2, m_a",
    "payload": "[low, high] kg, uniform",
    "stiffness": "relative half-width for k_t",
    "friction": "relative half-width for Gfs and Gfc (one factor) and for b (another)",
    "damping": "relative half-width for b_t",
    "quantization": "encoder resolution (m) applied to the measured positions; 0: off",
    "noise": "standard deviation (m) of position noise, held for 1/noise_rate s; 0: off",
    "noise_rate": "Hz at which the noise is redrawn",
    "trajectories": "names among T1-T4",
    "plant": "elastic or rigid",
    "measurement": "link or motor",
    "omega": "pole-placement bandwidth of the default gains (rad/s)",
    "chunk": "samples per chunk file (memory is bounded by it)",
}
MASS_NAMES = ("m", "m1", "m2", "ms1", "ms2", "J1", "J2", "m_a")
SAMPLED = MASS_NAMES + ("dm", "k_t", "Gfs", "Gfc", "b", "b_t")


def load_config(path=None, overrides: dict | None = None) -> dict:
    """The default configuration updated from a TOML/JSON file and ``overrides``."""
    cfg = dict(DEFAULT_CONFIG)
    data = {}
    if path:
        path = pathlib.Path(path)
        if not path.is_file():
            raise ConfigError(f"sweep config {str(path)!r} does not exist")
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(path.read_text())
            elif path.suffix.lower() == ".toml":
                data = tomllib.loads(path.read_text())
            else:
                raise ConfigError(f"sweep config {str(path)!r}: unknown format; allowed: .toml, .json")
        except (json.JSONDecodeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"sweep config {str(path)!r} is malformed: {err}") from None
    data.update(overrides or {})
    unknown = sorted(set(data) - set(cfg))
    if unknown:
        raise ConfigError(f"sweep config: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(cfg)}")
    cfg.update(data)
    for k in ("masses", "stiffness", "friction", "damping"):
        v = cfg[k]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 <= v < 1:
            raise ConfigError(f"sweep config: {k} = {v!r} must be a number in [0, 1)")
    lo_hi = cfg["payload"]
    if (not isinstance(lo_hi, (list, tuple)) or len(lo_hi) != 2
            or not all(isinstance(v, (int, float)) for v in lo_hi) or not 0 <= lo_hi[0] <= lo_hi[1]):
        raise ConfigError(f"sweep config: payload = {lo_hi!r} must be [low, high] with 0 <= low <= high")
    for k in ("quantization", "noise"):
        if not isinstance(cfg[k], (int, float)) or cfg[k] < 0:
            raise ConfigError(f"sweep config: {k} = {cfg[k]!r} must be a number >= 0")
    if not isinstance(cfg["chunk"], int) or cfg["chunk"] < 1:
        raise ConfigError(f"sweep config: chunk = {cfg['chunk']!r} must be a positive integer")
    bad = [t for t in cfg["trajectories"] if t not in PAPER_TRAJECTORIES]
    if bad or not cfg["trajectories"]:
        raise ConfigError(f"sweep config: trajectories {bad or '[]'} invalid; allowed: T1, T2, T3, T4")
    return cfg


def sample_parameters(params: Params, cfg: dict, seed: int, start: int, stop: int) -> dict:
    """The perturbed values of samples ``start..stop-1``: ``{name: array}`` (see module doc)."""
    base = jax.random.PRNGKey(seed)
    idx = jnp.arange(start, stop)
    u = np.asarray(jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(base, i), (len(MASS_NAMES) + 5,)))(idx))
    out = {}
    for j, name in enumerate(MASS_NAMES):
        out[name] = float(getattr(params, name)) * (1 + cfg["masses"] * (2 * u[:, j] - 1))
    j = len(MASS_NAMES)
    lo, hi = cfg["payload"]
    out["dm"] = lo + (hi - lo) * u[:, j]
    out["k_t"] = float(params.k_t) * (1 + cfg["stiffness"] * (2 * u[:, j + 1] - 1))
    fric = 1 + cfg["friction"] * (2 * u[:, j + 2] - 1)
    out["Gfs"], out["Gfc"] = float(params.Gfs) * fric, float(params.Gfc) * fric
    out["b"] = float(params.b) * (1 + cfg["friction"] * (2 * u[:, j + 3] - 1))
    out["b_t"] = float(params.b_t) * (1 + cfg["damping"] * (2 * u[:, j + 4] - 1))
    return out


def _manifest(controller, gains, samples, seed, cfg, params, engine) -> dict:
    return dict(version=1, controller=controller, gains=gains, samples=int(samples), seed=int(seed),
                config=cfg, params=params.as_dict(), engine=dataclasses.asdict(as_engine(engine)))


def _check_manifest(path: pathlib.Path, manifest: dict):
    if not path.exists():
        path.write_text(json.dumps(manifest, indent=2, sort_keys=True))
        return
    old = json.loads(path.read_text())
    if old == json.loads(json.dumps(manifest)):
        return
    diffs = []
    for key in sorted(set(old) | set(manifest)):
        a, b = old.get(key), json.loads(json.dumps(manifest.get(key)))
        if a != b:
            if isinstance(a, dict) and isinstance(b, dict):
                sub = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
                diffs.append(f"{key} ({', '.join(f'{k}: {a.get(k)!r} -> {b.get(k)!r}' for k in sub)})")
            else:
                diffs.append(f"{key}: {a!r} -> {b!r}")
    raise ConfigError(f"{path.parent} holds a sweep of another command or config, so it cannot be "
                      f"resumed: {'; '.join(diffs)}. Use another --out directory or delete it.")


def run_sweep(controller: str, out_dir, *, samples: int, seed: int = 0, gains: dict | None = None,
              config: dict | None = None, params: Params | None = None, progress: bool = True,
              sign: str = "tanh", fig_format: str = "png", engine="fast") -> pd.DataFrame:
    """Run (or resume) a sweep into ``out_dir`` on ``engine`` (:func:`~biglide_jax.sim.run_members`).

    Returns the results (the DataFrame of ``results.parquet``: one row per sample and
    trajectory, the sampled parameters, the criteria, ``stable``, ``failure``, ``t_end`` and ``engine``), with
    the summary of ``summary.json`` in ``frame.attrs``. The figures are written as
    ``fig_format`` (png, pdf or svg).
    """
    check_format(fig_format)
    if not isinstance(samples, int) or samples < 1:
        raise ConfigError(f"--samples {samples!r} must be a positive integer")
    params = paper_params() if params is None else params
    cfg = load_config(None, config or {})
    out = pathlib.Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    _check_manifest(out / "manifest.json", _manifest(controller, gains or {}, samples, seed, cfg, params,
                                                         engine))

    ctrl = make_controller(controller, params, sign)
    trajs = [paper_trajectory(t) for t in cfg["trajectories"]]
    per_traj_gains = [make_gains(ctrl, tr.start, omega=cfg["omega"], overrides=gains) for tr in trajs]
    nt = len(trajs)
    chunk = cfg["chunk"]
    n_chunks = -(-samples // chunk)
    bar = tqdm(total=samples * nt, desc=f"sweep {controller}", unit="rollout", disable=not progress)
    stacked_traj = jax.tree.map(lambda *xs: jnp.stack(xs), *trajs)
    stacked_gain = jax.tree.map(lambda *xs: jnp.stack(xs), *per_traj_gains)
    t_start = time.perf_counter()
    marks = []
    for c in range(n_chunks):
        lo, hi = c * chunk, min((c + 1) * chunk, samples)
        fname = out / "chunks" / f"part-{c:06d}.parquet"
        if fname.exists():
            bar.update((hi - lo) * nt)
            continue
        vals = sample_parameters(params, cfg, seed, lo, hi)
        n = (hi - lo) * nt
        rep = lambda a: jnp.asarray(np.repeat(np.asarray(a, dtype=float), nt))  # sample-major
        tidx = np.tile(np.arange(nt), hi - lo)
        p_b = Params(**{k: rep(vals[k]) if k in vals else jnp.full(n, float(getattr(params, k)))
                        for k in PARAM_NAMES})
        plant = make_plant(params, cfg["plant"], 0.0, measurement=cfg["measurement"])
        plants = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), plant)
        plants = eqx.tree_at(lambda p: (p.params, p.dm), plants, (p_b, rep(vals["dm"])))
        if cfg["quantization"] > 0 or cfg["noise"] > 0:
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed + 1), i))(
                jnp.asarray(np.repeat(np.arange(lo, hi), nt) * nt + tidx))
            plants = jax.vmap(lambda pl, k: SensedPlant(pl, cfg["quantization"], cfg["noise"],
                                                        cfg["noise_rate"], k))(plants, keys)
        traj_b = jax.tree.map(lambda x: x[tidx], stacked_traj)
        gain_b = jax.tree.map(lambda x: x[tidx], stacked_gain)
        res = run_members(plants, ctrl, gain_b, traj_b, engine=engine)
        frame = {"sample": np.repeat(np.arange(lo, hi), nt),
                 "trajectory": np.array(cfg["trajectories"])[tidx]}
        for k in SAMPLED:
            frame[k] = np.repeat(vals[k], nt)
        ok = res["failure"] == 0
        for j, name in enumerate(("iae_x", "iae_y")):
            frame[name] = np.where(ok, res["iae"][:, j], np.inf)
        for j, name in enumerate(("isv_1", "isv_2")):
            frame[name] = np.where(ok, res["isv"][:, j], np.inf)
        frame["stable"] = ok
        frame["failure"] = [failure_reason(f) for f in res["failure"]]
        frame["t_end"] = res["t_end"]
        frame["engine"] = engine_labels(engine, res["engine"])
        tmp = fname.with_suffix(".tmp")
        pd.DataFrame(frame).to_parquet(tmp, index=False)
        os.replace(tmp, fname)
        bar.update(n)
        marks.append((time.perf_counter(), n))
    bar.close()
    elapsed = time.perf_counter() - t_start
    frames = [pd.read_parquet(out / "chunks" / f"part-{c:06d}.parquet") for c in range(n_chunks)]
    results = pd.concat(frames, ignore_index=True)
    tmp = out / "results.parquet.tmp"
    results.to_parquet(tmp, index=False)
    os.replace(tmp, out / "results.parquet")
    summary = summarize(results, cfg)
    rate = (sum(k for _, k in marks[1:]) / (marks[-1][0] - marks[0][0])) if len(marks) > 1 else math.nan
    summary.update(controller=controller, samples=samples, seed=seed, rollouts=int(len(results)),
                   seconds_this_run=round(elapsed, 2), marginal_rollouts_per_s=rate)
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    figures(results, out, fig_format)
    results.attrs.update(summary)
    return results


QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def summarize(results, cfg) -> dict:
    """Failure rate and IAE/ISV quantiles (over the stable rollouts) per trajectory."""
    out = {"failure_rate": float(1 - results["stable"].mean()), "per_trajectory": {}}
    for t, g in results.groupby("trajectory", sort=True):
        st = g[g["stable"]]
        q = lambda s: {f"q{int(p * 100):02d}": float(np.quantile(s, p)) for p in QUANTILES} if len(s) else {}
        out["per_trajectory"][t] = dict(
            failure_rate=float(1 - g["stable"].mean()), n=int(len(g)),
            failures={k: int(v) for k, v in g.loc[~g["stable"], "failure"].value_counts().items()},
            iae=q(st["iae_x"] + st["iae_y"]), isv=q(st["isv_1"] + st["isv_2"]))
    return out


def figures(results, out, fig_format: str = "png"):
    """Criteria distributions per trajectory, and a failure map over payload x stiffness."""
    trajs = sorted(results["trajectory"].unique())
    fig = new_figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for t in trajs:
        st = results[(results["trajectory"] == t) & results["stable"]]
        for ax, vals in zip(axes, (st["iae_x"] + st["iae_y"], st["isv_1"] + st["isv_2"])):
            vals = vals[vals > 0]
            if len(vals):
                ax.hist(np.log10(vals), bins=40, histtype="step", label=f"{t} ({len(vals)} stable)")
    axes[0].set(xlabel="log10 IAE x + y (m s)", ylabel="rollouts", title="IAE over stable samples")
    axes[1].set(xlabel="log10 ISV 1 + 2 (N^2 s)", title="ISV over stable samples")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no stable rollout", transform=ax.transAxes, ha="center")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out / f"criteria.{fig_format}")

    fig = new_figure(figsize=(6.5, 5))
    ax = fig.subplots()
    per_sample = results.groupby("sample").agg(dm=("dm", "first"), k_t=("k_t", "first"),
                                               failed=("stable", lambda s: 1 - s.mean()))
    h = ax.hexbin(per_sample["dm"], per_sample["k_t"], C=per_sample["failed"], gridsize=20,
                  reduce_C_function=np.mean, cmap="RdYlGn_r", vmin=0, vmax=1)
    fig.colorbar(h, ax=ax, label="fraction of trajectories failed")
    ax.set(xlabel="payload dm (kg)", ylabel="joint stiffness k_t (N/m)", title="failure map")
    fig.tight_layout()
    save_figure(fig, out / f"failure_map.{fig_format}")


def config_digest(cfg: dict) -> str:
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:12]
