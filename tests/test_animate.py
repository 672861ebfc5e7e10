"""`biglide animate` / `bj.animate`: the files decode, with the frames and size asked for."""

import json

import numpy as np
import pytest
from PIL import Image

import biglide_jax as bj
from biglide_jax.cli import main
from biglide_jax.io._animate import spring_deflection

P = bj.paper_params()
SHORT = ["--controller", "ctc", "--from=-0.02,0.045", "--to=0.02,0.05", "--move-time", "0.4",
         "--horizon", "0.6"]


def _last_json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_animate_gif_from_a_simulation(tmp_path, capsys):
    out = tmp_path / "run.gif"
    assert main(["animate", *SHORT, "--plant", "rigid", "--fps", "10", "--duration", "1.2",
                 "--out", str(out), "--json"]) == 0
    info = _last_json(capsys)
    assert info["frames"] == 12 and info["size"] == [640, 400]
    with Image.open(out) as im:
        assert im.n_frames == 12 and im.size == (640, 400)


def test_animate_from_a_saved_series(tmp_path, capsys):
    series = tmp_path / "s.parquet"
    assert main(["simulate", *SHORT, "--save", str(series)]) == 0
    capsys.readouterr()
    out = tmp_path / "run.gif"
    assert main(["animate", "--series", str(series), "--fps", "5", "--out", str(out), "--json"]) == 0
    info = _last_json(capsys)
    # real time by default: the 0.6 s rollout at 5 fps
    assert info["frames"] == 3 and info["exaggerate"] == 5.0
    with Image.open(out) as im:
        assert im.n_frames == 3 and im.size == (640, 400)


@pytest.mark.slow  # the GIF tests run the same frames by default; this adds the ffmpeg writer
def test_animate_mp4(tmp_path):
    iio = pytest.importorskip("imageio_ffmpeg")
    res = bj.simulate("ctc", "T2", plant="rigid", n_save=101)
    info = bj.animate(res, tmp_path / "t2.mp4", P, elastic=False, fps=8, duration=1.0)
    assert info["frames"] == 8
    reader = iio.read_frames(str(tmp_path / "t2.mp4"))
    meta = next(reader)
    frames = sum(1 for _ in reader)
    assert tuple(meta["size"]) == (640, 400) and frames == 8


def test_animate_refuses_bad_input(tmp_path, capsys):
    assert main(["animate", "--series", str(tmp_path / "none.csv"), "--out", str(tmp_path / "a.gif")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["animate", *SHORT, "--plant", "rigid", "--out", str(tmp_path / "a.avi")]) == 2
    assert "unknown format" in capsys.readouterr().err


def test_spring_deflection_matches_the_simulated_state():
    """The deflection reconstructed from the pose series alone equals q_a - IGM(P) of the
    simulated elastic state at the end of a move (damped, so the state has settled)."""
    p = P.replace(zeta_t=0.6, b_t=bj.calibrate_damping(P, 0.6))
    plant = bj.make_plant(p, "elastic", 0.3)
    ctrl = bj.make_controller("ctc", p)
    traj = bj.Quintic((-0.02, 0.045), (0.02, 0.05), 0.5, 1.5)
    g = ctrl.default_gains(bj.DEFAULT_OMEGA, traj.start)
    r = bj.rollout(plant, ctrl, g, traj, n_save=601)
    assert int(r.failure) == 0
    d = spring_deflection(p, np.asarray(r.ts), np.asarray(r.P), 0.3)
    x = np.asarray(r.final_state)
    true = x[0:2] - np.asarray(bj.igm(p, x[2:4]))
    np.testing.assert_allclose(d[-1], true, rtol=0.02)
    assert np.all(np.abs(d) < 0.02)
