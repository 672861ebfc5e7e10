"""Monte Carlo robustness sweeps over perturbed plants: sampled, chunked, resumable.

Sample ``i`` of a sweep draws its perturbations from ``fold_in(PRNGKey(seed), i)``
alone, and every rollout is computed elementwise, so the results do not depend on the
chunk size, the number of devices, the number of Dask workers or on where a run was
interrupted. Each finished chunk is written atomically and durably to ``DIR/chunks/``
and then recorded, with its sha256, in ``DIR/manifest.json``, which also holds the
command and configuration (a rerun with a different one is refused). A rerun of the
same command skips the chunks whose checksum matches and recomputes the others
(missing, truncated, corrupt), saying so. ``DIR/sweep.lock`` is held for the run: a
second sweep on the directory is refused. The chunks are computed here, or on a Dask
cluster (``scheduler``/``workers``, :mod:`._dask`) whose workers return their columns
to this process, which writes every file as an in-process run does.

Default perturbations (uniform, relative half-widths; :data:`DEFAULT_CONFIG`): masses
(m, m1, m2, ms1, ms2, J1, J2, m_a) +-10 %, payload in [0, 0.816] kg, joint stiffness
k_t +-20 %, friction (Gfs and Gfc by one factor, so Gfc <= Gfs holds; b by another)
+-30 %, joint damping b_t +-30 %; optional encoder quantisation and sensor noise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import pathlib
import sys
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
from ..io._files import directory_lock, make_dir, output_error, sha256_file, write_atomic
from ..io._json import jsonable as _jsonable
from ..io._plotting import check_format, new_figure, save_figure
from ..model._params import PARAM_NAMES, Params, paper_params
from ..plants import SensedPlant
from ..sim._engine import FAST, Engine, as_engine, engine_labels, run_members
from ..sim._closedloop import failure_reason
from ..trajectories._trajectories import PAPER_TRAJECTORIES, paper_trajectory
from ._dask import check_cluster_options, cluster_client, map_chunks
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
    # 1,024 samples (4,096 runs, a few seconds of work, what an interruption can lose): the
    # fallback and the refinements of a larger chunk run in fewer, fuller calls; a
    # 4,096-sample sweep took 21.0-21.5 s against 24.1 s in chunks of 256 (BENCHMARKS.md,
    # log row 88)
    "chunk": 1024,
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


def chunk_name(c: int) -> str:
    return f"part-{c:06d}.parquet"


def _say(line: str):
    """A one-line notice to the user, on stderr (above the progress bar, if any)."""
    tqdm.write(f"sweep: {line}", file=sys.stderr)


def _open_manifest(path: pathlib.Path, manifest: dict) -> dict:
    """Write the manifest of a new sweep, or check that ``path`` holds this one; returns the
    checksum records of the finished chunks (``{name: {sha256, bytes, rows}}``)."""
    if not path.exists():
        _write_manifest(path, manifest, {})
        return {}
    try:
        old = json.loads(path.read_text())
        records = dict(old.pop("chunks", {}))
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError, ValueError) as err:
        raise ConfigError(f"{path} is not a sweep manifest ({err}), so {path.parent} cannot be resumed; "
                          "use another --out directory or delete it") from None
    except OSError as err:
        raise ConfigError(f"cannot read {path}: {err.strerror or err}") from None
    if old == json.loads(json.dumps(manifest)):
        return records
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


def _write_manifest(path: pathlib.Path, manifest: dict, records: dict):
    """The manifest with the chunk records, written atomically (after the chunks it lists)."""
    data = dict(manifest, chunks={k: records[k] for k in sorted(records)})
    write_atomic(path, json.dumps(data, indent=2, sort_keys=True).encode())


def _chunks_to_compute(chunks: pathlib.Path, records: dict, n_chunks: int) -> list[int]:
    """The chunks that are not finished: missing, without a record (the run stopped between
    writing the chunk and the manifest, or an older version wrote it) or not matching the
    checksum of their record (corrupt or truncated), which the user is told of."""
    todo, corrupt, unrecorded, lost = [], [], [], []
    for c in range(n_chunks):
        name = chunk_name(c)
        f, rec = chunks / name, records.get(name)
        if f.is_file():
            if (isinstance(rec, dict) and f.stat().st_size == rec.get("bytes")
                    and sha256_file(f) == rec.get("sha256")):
                continue
            (corrupt if rec is not None else unrecorded).append(name)
        elif rec is not None:
            lost.append(name)
        records.pop(name, None)
        todo.append(c)
    ours = [chunks.parent / f"{n}.tmp" for n in ("manifest.json", "results.parquet", "summary.json")]
    for tmp in [*chunks.glob("part-*.parquet.tmp"), *ours]:  # writes cut short: never counted
        with contextlib.suppress(OSError):  # (most do not exist)
            tmp.unlink()
    if corrupt:
        _say(f"{len(corrupt)} chunk(s) in {chunks} do not match their checksum in the manifest (corrupt "
             f"or truncated): {', '.join(corrupt)}; recomputing them")
    if lost:
        _say(f"{len(lost)} chunk(s) recorded in the manifest are missing from {chunks}: "
             f"{', '.join(lost)}; recomputing them")
    if unrecorded:
        _say(f"{len(unrecorded)} chunk(s) in {chunks} have no checksum in the manifest (written by an older "
             f"version, or the run stopped before recording them): {', '.join(unrecorded)}; recomputing them")
    return todo


@dataclasses.dataclass
class SweepTask:
    """Everything a worker needs to compute any chunk of one sweep (small and picklable)."""

    controller: str
    gains: dict
    seed: int
    cfg: dict
    params: Params
    sign: str
    engine: Engine = FAST

    @property
    def key(self) -> str:
        text = json.dumps([self.controller, self.gains, self.cfg, self.params.as_dict(), self.sign],
                          sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


_PREPARED: dict = {}  # SweepTask.key -> (controller, stacked trajectories, stacked gains)


def _prepare(task: SweepTask):
    """The controller and the stacked references and gains of a sweep, once per process."""
    if task.key not in _PREPARED:
        ctrl = make_controller(task.controller, task.params, task.sign)
        trajs = [paper_trajectory(t) for t in task.cfg["trajectories"]]
        per_traj_gains = [make_gains(ctrl, tr.start, omega=task.cfg["omega"], overrides=task.gains)
                          for tr in trajs]
        if len(_PREPARED) >= 4:
            _PREPARED.clear()
        _PREPARED[task.key] = (ctrl, jax.tree.map(lambda *xs: jnp.stack(xs), *trajs),
                               jax.tree.map(lambda *xs: jnp.stack(xs), *per_traj_gains))
    return _PREPARED[task.key]


def sweep_chunk(task: SweepTask, lo: int, hi: int) -> dict:
    """The result columns (NumPy arrays) of samples ``lo..hi-1`` x the trajectories: the
    work of one chunk, the same in this process and on a Dask worker."""
    ctrl, stacked_traj, stacked_gain = _prepare(task)
    cfg, params, seed = task.cfg, task.params, task.seed
    nt = len(cfg["trajectories"])
    vals = sample_parameters(params, cfg, seed, lo, hi)
    n = (hi - lo) * nt
    rep = lambda a: jnp.asarray(np.repeat(np.asarray(a, dtype=float), nt))  # sample-major
    tidx = np.tile(np.arange(nt), hi - lo)
    # dtype given: a strongly typed leaf like those of `evaluate`, so that both run one
    # compiled program (a weakly typed one compiles another; the numbers are the same)
    p_b = Params(**{k: rep(vals[k]) if k in vals else jnp.full(n, float(getattr(params, k)), dtype=float)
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
    res = run_members(plants, ctrl, gain_b, traj_b, engine=task.engine)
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
    frame["engine"] = engine_labels(task.engine, res["engine"], res["float32"])
    return frame


def _parquet_bytes(frame) -> bytes:
    buf = io.BytesIO()
    pd.DataFrame(frame).to_parquet(buf, index=False)
    return buf.getvalue()


def run_sweep(controller: str, out_dir, *, samples: int, seed: int = 0, gains: dict | None = None,
              config: dict | None = None, params: Params | None = None, progress: bool = True,
              sign: str = "tanh", fig_format: str = "png", scheduler=None,
              workers: int | None = None, engine="fast") -> pd.DataFrame:
    """Run (or resume) a sweep into ``out_dir`` on ``engine`` (:func:`~biglide_jax.sim.run_members`).

    Returns the results (the DataFrame of ``results.parquet``: one row per sample and
    trajectory, the sampled parameters, the criteria, ``stable``, ``failure``, ``t_end`` and ``engine``), with
    the summary of ``summary.json`` in ``frame.attrs``. The figures are written as
    ``fig_format`` (png, pdf or svg).

    ``scheduler`` (a Dask scheduler's address, or a ``distributed.Client``) or
    ``workers`` (start a local cluster of that many worker processes) computes the
    chunks on a Dask cluster; the files written are the same, byte for byte. The
    directory is locked for the run (a second sweep on it is refused); each chunk is
    written atomically and recorded in ``manifest.json`` with its sha256, checked when a
    run resumes (a corrupt or truncated chunk is recomputed). An unwritable directory
    or a full disk raises :class:`OutputError`; the finished chunks stay.
    """
    check_format(fig_format)
    if not isinstance(samples, int) or samples < 1:
        raise ConfigError(f"--samples {samples!r} must be a positive integer")
    on_cluster = check_cluster_options(scheduler, workers)
    params = paper_params() if params is None else params
    cfg = load_config(None, config or {})
    out = make_dir(out_dir)
    with directory_lock(out, "sweep"):
        chunks = make_dir(out / "chunks")
        mpath = out / "manifest.json"
        manifest = _manifest(controller, gains or {}, samples, seed, cfg, params, engine)
        records = _open_manifest(mpath, manifest)
        task = SweepTask(controller, dict(gains or {}), int(seed), cfg, params, sign, as_engine(engine))
        _prepare(task)  # the controller and the gains are checked before anything runs
        nt, chunk = len(cfg["trajectories"]), cfg["chunk"]
        bounds = [(lo, min(lo + chunk, samples)) for lo in range(0, samples, chunk)]
        todo = _chunks_to_compute(chunks, records, len(bounds))
        bar = tqdm(total=samples * nt, desc=f"sweep {controller}", unit="rollout", disable=not progress)
        pending = set(todo)
        bar.update(nt * sum(hi - lo for c, (lo, hi) in enumerate(bounds) if c not in pending))
        t_start = time.perf_counter()
        marks = []

        def finish(c, frame):
            # The chunk is durable before the manifest records it.
            data = _parquet_bytes(frame)
            name = chunk_name(c)
            digest = write_atomic(chunks / name, data)
            records[name] = dict(sha256=digest, bytes=len(data), rows=int(len(frame["sample"])))
            _write_manifest(mpath, manifest, records)
            bar.update(len(frame["sample"]))
            marks.append((time.perf_counter(), len(frame["sample"])))

        try:
            if on_cluster and todo:
                with cluster_client(scheduler, workers, say=_say) as client:
                    for i, frame in map_chunks(client, sweep_chunk, [(task, *bounds[c]) for c in todo],
                                               name="sweep-chunk"):
                        finish(todo[i], frame)
            else:
                for c in todo:
                    finish(c, sweep_chunk(task, *bounds[c]))
        finally:
            bar.close()
        elapsed = time.perf_counter() - t_start
        frames = [pd.read_parquet(chunks / chunk_name(c)) for c in range(len(bounds))]
        results = pd.concat(frames, ignore_index=True)
        write_atomic(out / "results.parquet", _parquet_bytes(results))
        summary = summarize(results, cfg)
        rate = (sum(k for _, k in marks[1:]) / (marks[-1][0] - marks[0][0])) if len(marks) > 1 else math.nan
        summary.update(controller=controller, samples=samples, seed=seed, rollouts=int(len(results)),
                       seconds_this_run=round(elapsed, 2), marginal_rollouts_per_s=rate)
        write_atomic(out / "summary.json", json.dumps(_jsonable(summary), indent=2).encode())
        try:
            figures(results, out, fig_format)
        except OSError as err:
            raise output_error(err.filename or out, err) from None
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
