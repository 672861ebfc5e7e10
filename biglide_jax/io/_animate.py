r"""An animation of one rollout (GIF through Pillow, MP4 through an ffmpeg binary), drawn with
matplotlib's animation writers on a figure made without pyplot.

The frame shows the rail, the struts from the joint carts to the platform, the actuators
joined to the carts by their springs, the reference path, the path traced so far, and
the time with the criteria accumulated so far. The time series of a run hold the true
pose and the forces, not the actuator positions; the springs' deflection
:math:`\delta = q_a - q` is reconstructed from the pose alone: the spring force is the
linkage's inverse dynamics, :math:`\Gamma_t = M_L(P)\ddot P + N_L(P, \dot P)` (the
derivatives by finite differences of the samples), and
:math:`k_t \delta + b_t \dot\delta = \Gamma_t` is integrated exactly on the sample grid
from rest. It is a few millimetres, so it is drawn magnified by ``exaggerate`` (said in
the frame).
"""

from __future__ import annotations

import pathlib

import matplotlib
import numpy as np
import pandas as pd
from matplotlib import animation
from matplotlib.patches import Rectangle

try:
    import imageio_ffmpeg
except ImportError:  # optional: without it only GIF can be written
    imageio_ffmpeg = None

from .._errors import ConfigError
from ..model._dynamics import inverse_dynamics
from ..model._kinematics import igm
from ._plotting import new_figure

VIDEO_FORMATS = (".gif", ".mp4")
SERIES_COLUMNS = ("t", "x", "y", "x_ref", "y_ref", "Gamma_1", "Gamma_2")


def load_series(source) -> dict:
    """The series ``{t, P, P_ref, force}`` (finite samples only) of a simulation result
    (``bj.simulate(..., n_save=N)``), a mapping or DataFrame with the columns of
    ``biglide simulate --save`` (t, x, y, x_ref, y_ref, Gamma_1, Gamma_2), or such a file
    (.csv, .parquet or .npz)."""
    if isinstance(source, (str, pathlib.Path)):
        path = pathlib.Path(source)
        if not path.is_file():
            raise ConfigError(f"series file {str(path)!r} does not exist")
        if path.suffix == ".npz":
            with np.load(path) as z:
                source = {k: z[k] for k in z.files}
        elif path.suffix == ".parquet":
            source = pd.read_parquet(path)
        elif path.suffix == ".csv":
            source = pd.read_csv(path)
        else:
            raise ConfigError(f"series file {str(path)!r}: unknown format; allowed: .csv, .parquet, .npz")
    if hasattr(source, "ts") and hasattr(source, "P"):
        if source.ts is None:
            raise ConfigError("the simulation result has no time series: run it with n_save > 0")
        t, P, P_ref, F = (np.asarray(v, dtype=float) for v in (source.ts, source.P, source.P_ref, source.force))
    else:
        missing = [c for c in SERIES_COLUMNS if c not in source]
        if missing:
            raise ConfigError(f"series: missing column(s) {', '.join(missing)}; expected {', '.join(SERIES_COLUMNS)}")
        col = lambda k: np.asarray(source[k], dtype=float)
        t = col("t")
        P = np.stack([col("x"), col("y")], -1)
        P_ref = np.stack([col("x_ref"), col("y_ref")], -1)
        F = np.stack([col("Gamma_1"), col("Gamma_2")], -1)
    ok = np.isfinite(t) & np.all(np.isfinite(P), -1)
    if ok.sum() < 3:
        raise ConfigError("series: fewer than 3 finite samples to animate")
    return dict(t=t[ok], P=P[ok], P_ref=P_ref[ok], force=F[ok])


def spring_deflection(params, t, P, dm: float = 0.0) -> np.ndarray:
    """``q_a - q`` (m) of the elastic plant's springs along a pose series (module doc)."""
    dP = np.gradient(P, t, axis=0)
    ddP = np.gradient(dP, t, axis=0)
    Gt = np.asarray(inverse_dynamics(params, P, dP, ddP, dm, linkage=True))
    k_t, b_t = float(params.k_t), float(params.b_t)
    if b_t <= 0:
        return Gt / k_t
    d = np.empty_like(Gt)
    d[0] = Gt[0] / k_t
    for i in range(len(t) - 1):
        e = np.exp(-(t[i + 1] - t[i]) * k_t / b_t)
        d[i + 1] = e * d[i] + (1 - e) * 0.5 * (Gt[i] + Gt[i + 1]) / k_t
    return d


def _cumulative(t, v):
    return np.concatenate([np.zeros((1,) + v.shape[1:]), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], 0)])


def _writer(path: pathlib.Path, fps: float):
    if path.suffix == ".gif":
        return animation.PillowWriter(fps=fps), {}
    if path.suffix == ".mp4":
        if imageio_ffmpeg is None:
            raise ConfigError("MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                              "write a .gif instead")
        return (animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"]),
                {"animation.ffmpeg_path": imageio_ffmpeg.get_ffmpeg_exe()})
    raise ConfigError(f"animation {str(path)!r}: unknown format {path.suffix!r}; allowed: "
                      + ", ".join(VIDEO_FORMATS))


def _zigzag(x0, y0, x1, y1, n=8, width=2.0):
    """A spring's polyline from (x0, y0) to (x1, y1) (mm)."""
    s = np.linspace(0, 1, 2 * n + 3)
    off = np.zeros_like(s)
    off[2:-2] = width * np.where(np.arange(len(s) - 4) % 2 == 0, 1.0, -1.0)
    dx, dy = x1 - x0, y1 - y0
    L = max(np.hypot(dx, dy), 1e-12)
    nx, ny = -dy / L, dx / L
    return x0 + s * dx + off * nx, y0 + s * dy + off * ny


def animate(source, path, params, *, elastic: bool = True, dm: float = 0.0, fps: float = 20.0,
            duration: float | None = None, exaggerate: float = 5.0, title: str = "",
            dpi: int = 80) -> dict:
    """Write the animation of a rollout to ``path`` (.gif or .mp4); returns
    ``dict(path, frames, fps, size, exaggerate)``.

    ``source``: see :func:`load_series`. ``duration``: the length of the video in seconds
    (default: the rollout's own, real time); ``fps`` frames per second, so the video has
    ``round(fps * duration)`` frames spread evenly over the rollout. ``elastic``: draw the
    actuators and springs of the elastic plant (their deflection magnified ``exaggerate``
    times); the rigid plant has the carts only.
    """
    path = pathlib.Path(path)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ConfigError(f"frame rate {fps} must be finite and > 0")
    if not (np.isfinite(exaggerate) and exaggerate > 0):
        raise ConfigError(f"exaggeration {exaggerate} must be finite and > 0")
    s = load_series(source)
    t, P, P_ref, F = s["t"], s["P"], s["P_ref"], s["force"]
    span = float(t[-1] - t[0])
    duration = span if duration is None else float(duration)
    if not (np.isfinite(duration) and duration > 0):
        raise ConfigError(f"duration {duration} s must be finite and > 0")
    n = max(2, int(round(fps * duration)))
    writer, rc = _writer(path, fps)

    q = np.asarray(igm(params, P))
    qa = q + exaggerate * spring_deflection(params, t, P, dm) if elastic else q
    iae = _cumulative(t, np.abs(P_ref - P))
    isv = _cumulative(t, F**2)
    mm = 1e3
    fig = new_figure(figsize=(8, 5))
    ax = fig.subplots()
    xs = np.concatenate([q.ravel(), qa.ravel(), P[:, 0]]) * mm
    y_top = max(np.max(P[:, 1]), np.max(P_ref[:, 1])) * mm
    rail_y, act_y = 0.0, -12.0
    ax.set_xlim(xs.min() - 15, xs.max() + 15)
    ax.set_ylim(act_y - 10, y_top + 15)
    ax.set_aspect("equal")
    ax.axhline(rail_y, color="0.5", lw=3, zorder=0)
    if elastic:
        ax.axhline(act_y, color="0.75", lw=3, zorder=0)
    ax.plot(P_ref[:, 0] * mm, P_ref[:, 1] * mm, "k--", lw=1, label="reference path")
    traced, = ax.plot([], [], "C0-", lw=1.5, label="traced path")
    struts = [ax.plot([], [], "k-", lw=2.5)[0] for _ in range(2)]
    springs = [ax.plot([], [], "C2-", lw=1.2)[0] for _ in range(2)] if elastic else []
    carts = [ax.add_patch(Rectangle((0, 0), 8, 5, color="C1", zorder=3)) for _ in range(2)]
    acts = [ax.add_patch(Rectangle((0, 0), 10, 6, color="C4", zorder=3)) for _ in range(2)] if elastic else []
    ref_dot, = ax.plot([], [], "kx", ms=8)
    platform, = ax.plot([], [], "o", color="C3", ms=9, zorder=4, label="platform")
    text = ax.text(0.01, 0.98, "", transform=ax.transAxes, va="top", family="monospace", fontsize=8)
    ax.set(xlabel="x (mm)", ylabel="y (mm)",
           title=title + (f" (spring deflection x{exaggerate:g})" if elastic else ""))
    ax.legend(loc="upper right", fontsize=7)
    frames = np.linspace(t[0], t[-1], n)
    with matplotlib.rc_context({**rc, "savefig.bbox": "standard"}):
        with writer.saving(fig, str(path), dpi):
            for tf in frames:
                k = min(int(np.searchsorted(t, tf, side="right")) - 1, len(t) - 1)
                Pk = P[k] * mm
                traced.set_data(P[:k + 1, 0] * mm, P[:k + 1, 1] * mm)
                for i in range(2):
                    struts[i].set_data([q[k, i] * mm, Pk[0]], [rail_y, Pk[1]])
                    carts[i].set_xy((q[k, i] * mm - 4, rail_y - 2.5))
                    if elastic:
                        acts[i].set_xy((qa[k, i] * mm - 5, act_y - 3))
                        springs[i].set_data(*_zigzag(qa[k, i] * mm, act_y + 3, q[k, i] * mm, rail_y - 2.5))
                platform.set_data([Pk[0]], [Pk[1]])
                ref_dot.set_data([P_ref[k, 0] * mm], [P_ref[k, 1] * mm])
                text.set_text(f"t = {t[k]:6.3f} s\nIAE x, y = {iae[k, 0]:.3e}, {iae[k, 1]:.3e} m s\n"
                              f"ISV 1, 2 = {isv[k, 0]:.3e}, {isv[k, 1]:.3e} N^2 s")
                writer.grab_frame()
    w, h = (int(round(v * dpi)) for v in fig.get_size_inches())
    return dict(path=str(path), frames=n, fps=fps, size=[w, h], exaggerate=exaggerate if elastic else None)
