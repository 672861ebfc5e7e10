"""Linear analysis (python-control models by automatic differentiation) and `biglide bode`."""

import json

import control
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.analysis import axis_loops, frequency_grid, margins, peaks, resonances
from biglide_jax.cli import main

P = bj.paper_params()
T1_START = bj.PAPER_TRAJECTORIES["T1"][0]
POSES = [(float(P.x_ref), float(P.y_ref)), T1_START]


def _match(a, b, rtol):
    """Every value of ``a`` has one of ``b`` within ``rtol`` of the largest, and the counts agree."""
    a, b = np.asarray(a, complex), np.asarray(b, complex)
    assert a.shape == b.shape
    scale = max(np.abs(a).max(), 1.0)
    for v in a:
        assert np.min(np.abs(b - v)) <= rtol * scale, (v, b)
    for v in b:
        assert np.min(np.abs(a - v)) <= rtol * scale, (v, a)


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("dm", [0.0, 0.816])
def test_plant_poles_are_the_modes(pose, dm):
    undamped = P.replace(b=0.0, b_t=0.0)
    plant = bj.ElasticPlant(undamped, dm, friction="none")
    G = bj.linearize(plant, pose).plant
    assert isinstance(G, control.StateSpace) and (G.ninputs, G.noutputs, G.nstates) == (2, 2, 8)
    m = bj.modes(P, pose, dm)
    # undamped: s^2 = -omega^2, each eigenvalue of the stiffness matrix twice
    omega_sq = np.sort(-(control.poles(G) ** 2).real)
    np.testing.assert_allclose(omega_sq, np.repeat(m.omega_sq, 2), atol=1e-6 * m.omega_sq.max())
    np.testing.assert_allclose([r["omega"] for r in resonances(G)], m.elastic_rad_s, rtol=1e-9)


def test_damped_plant_poles_give_the_damping_ratio():
    # lower_mode_damping_ratio linearises without the actuators' viscous friction b
    G = bj.linearize(bj.ElasticPlant(P.replace(b=0.0), 0.0, friction="none"), POSES[0]).plant
    lower = resonances(G)[0]
    assert lower["zeta"] == pytest.approx(bj.lower_mode_damping_ratio(P), rel=1e-6)
    assert lower["zeta"] == pytest.approx(float(P.zeta_t), rel=1e-6)


@pytest.mark.parametrize("pose", POSES)
def test_bode_peak_at_lower_elastic_mode(pose):
    light = P.replace(b=0.0)
    light = light.replace(b_t=bj.calibrate_damping(light, 0.02))
    plant = bj.ElasticPlant(light, 0.0, friction="none")
    w1 = float(bj.modes(light, pose).elastic_rad_s[0])
    for output in ("pose", "joint"):
        G = bj.linearize(plant, pose, output=output).plant
        found = peaks(G, frequency_grid(5.0, 200.0, 20000))
        assert found, output
        lowest = min(p["omega"] for p in found)
        assert lowest == pytest.approx(w1, rel=0.01), (output, found)


@pytest.mark.parametrize("name", ["ctc", "pid-op", "smc-bs"])
def test_closed_loop_poles_are_the_linearised_eigenvalues(name):
    plant = bj.make_plant(P, "elastic", 0.0, friction="none")
    ctrl = bj.make_controller(name, P)
    g = ctrl.default_gains(bj.DEFAULT_OMEGA, T1_START)
    lin = bj.linearize(plant, T1_START, ctrl, g)
    assert lin.equilibrium_flag == 0
    ev, flag = bj.linearised_eigenvalues(plant, ctrl, g, T1_START)
    _match(control.poles(lin.closed_loop), np.asarray(ev), 1e-7)
    # the loop transfer closed on itself has the same poles: L is the whole loop
    _match(control.poles(control.feedback(lin.loop, np.eye(2))), np.asarray(ev), 1e-7)
    assert lin.loop.ninputs == lin.loop.noutputs == 2
    assert (lin.closed_loop.ninputs, lin.closed_loop.noutputs) == (2, 2)
    # integral action: the closed loop follows a constant reference exactly
    if ctrl.n_state:
        np.testing.assert_allclose(np.real(lin.closed_loop.dcgain()), np.eye(2), atol=1e-8)


def test_textbook_margins_match_python_control():
    L1 = control.tf([4.0], [1.0, 3.0, 2.0, 0.0])  # 4 / (s (s + 1) (s + 2)): GM 1.5 at sqrt(2)
    L2 = control.tf([2.0], [1.0, 3.0, 3.0, 1.0])  # 2 / (s + 1)^3: GM 4 at sqrt(3)
    loop = control.append(control.ss(L1), control.ss(L2))
    rows = margins(loop)
    for row, L in zip(rows, (L1, L2)):
        gm, pm, wcg, wcp = control.margin(L)
        assert row["gain_margin"] == pytest.approx(gm, rel=1e-9)
        assert row["phase_margin_deg"] == pytest.approx(pm, rel=1e-9)
        assert row["phase_crossover"] == pytest.approx(wcg, rel=1e-9)
        assert row["gain_crossover"] == pytest.approx(wcp, rel=1e-9)
    assert rows[0]["gain_margin"] == pytest.approx(1.5, rel=1e-6)
    assert rows[0]["phase_crossover"] == pytest.approx(np.sqrt(2.0), rel=1e-6)
    assert rows[1]["gain_margin"] == pytest.approx(4.0, rel=1e-6)
    # with the axes coupled the other loop's closing changes the axis loop
    coupled = control.ss(loop.A, loop.B, loop.C + 0.3 * np.fliplr(np.eye(2)) @ loop.C, loop.D)
    one = axis_loops(coupled)[0]
    alone = control.ss(coupled.A, coupled.B[:, :1], coupled.C[:1], coupled.D[:1, :1])
    assert not np.allclose(one(1j), alone(1j))


@pytest.mark.parametrize("pose, lo, hi", [(None, 28.0, 29.5), ("-0.04,0.025", 24.0, 27.0)])
def test_bode_json_default_plant(capsys, tmp_path, pose, lo, hi):
    argv = ["bode", "--json"] + ([f"--pose={pose}"] if pose else [])
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["controller"] == "smc-bs" and data["plant"] == "elastic"
    assert lo <= data["resonances"][0]["omega"] <= hi
    assert data["antiresonances"] and all(z["omega"] > 0 for z in data["antiresonances"])
    assert [m["actuator"] for m in data["margins"]] == [1, 2]
    for m in data["margins"]:
        assert set(m) >= {"gain_margin_db", "phase_margin_deg", "gain_crossover", "phase_crossover"}
    assert len(data["bandwidth"]) == 2 and isinstance(data["closed_loop_stable"], bool)


def test_bode_figure_in_each_format_and_tuned_gains(capsys, tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"kp": [250.0, 300.0], "kd": [30.0, 32.0], "ki": [900.0, 1000.0]}))
    for fmt, magic in (("svg", b"<?xml"), ("pdf", b"%PDF")):
        out = tmp_path / "bode"
        assert main(["bode", "--controller", "ctc", "--gains", str(gains), "--plot", str(out),
                     "--format", fmt]) == 0
        text = capsys.readouterr().out
        assert "phase margin" in text and "resonances:" in text
        assert (tmp_path / f"bode.{fmt}").read_bytes().startswith(magic)
    assert main(["bode", "--plot", str(tmp_path / "b.png"), "--format", "svg"]) == 2
    assert "does not end in .svg" in capsys.readouterr().err


def test_bode_rigid_plant_has_no_resonance(capsys):
    assert main(["bode", "--plant", "rigid", "--controller", "ctc", "--json"]) == 0
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["resonances"] == [] and data["antiresonances"] == []
    assert data["closed_loop_stable"] is True


def test_reproduce_margin_table_rows():
    from biglide_jax.studies._reproduce import _margin_lines

    ctrl = bj.make_controller("ctc", P)
    rows = bj.analysis.margin_rows(P, {"ctc": ctrl.default_gains(bj.DEFAULT_OMEGA, T1_START)}, label="tuned")
    assert [(r["controller"], r["pose"], r["actuator"], r["axis"]) for r in rows] == [
        ("ctc", "T1 start", 1, "x"), ("ctc", "T1 start", 2, "y"), ("ctc", "T2 start", 1, "x"),
        ("ctc", "T2 start", 2, "y")]
    lin = bj.linearize(bj.make_plant(P, "elastic", 0.0, friction="none"), T1_START, ctrl,
                       ctrl.default_gains(bj.DEFAULT_OMEGA, T1_START))
    assert rows[0]["phase_margin_deg"] == margins(lin.loop)[0]["phase_margin_deg"]
    text = "\n".join(_margin_lines(rows))
    assert "| ctc | T1 start | 1 |" in text and "gain margin (dB)" in text
