"""Batch evaluation and Monte Carlo sweeps: equal to single runs, validated, resumable."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pandas as pd
import pytest

import biglide_jax as bj
from biglide_jax.cli import main
from biglide_jax.studies._eval import evaluate, parse_gain_table, read_table
from biglide_jax.studies._sweep import load_config, run_sweep, sample_parameters

P = bj.paper_params()


def _gain_frame():
    return pd.DataFrame({"k": [9.95, 7.0, 12.0], "beta": [9.95, 11.0, 6.0],
                         "gamma_x": [40.0, 30.0, 50.0], "gamma_y": [40.0, 45.0, 35.0], "eps": [0.05, 0.08, 0.05]})


# ctc gain rows written by hand, as text (as read from a CSV): every gain different per
# axis (kd in the both-axes form), one row too weak to hold the payload, one invalid row.
EVAL_TABLE = {"kp_x": ["300", "150", "9", "-1"], "kp_y": ["420", "260", "12", "300"],
              "kd": ["30", "22", "3", "30"],
              "ki_x": ["900", "500", "10", "900"], "ki_y": ["1300", "700", "20", "900"]}
EVAL_DMS = (0.0, 0.4)
# The elastic plant at joint damping ratio 0.6 (at the paper's 0.3 most of these loops ring
# up); T2, from the top of the workspace, where the design rows hold 0.4 kg.
EVAL_PARAMS = P.replace(zeta_t=0.6, b_t=bj.calibrate_damping(P, 0.6))


def _table_gains(i):
    """Row i of EVAL_TABLE as ``simulate``'s gain overrides, read from the table itself."""
    t = EVAL_TABLE
    return {"kp": [float(t["kp_x"][i]), float(t["kp_y"][i])], "kd": float(t["kd"][i]),
            "ki": [float(t["ki_x"][i]), float(t["ki_y"][i])]}


@pytest.mark.parametrize("plant", ["rigid", "elastic"])
def test_eval_equals_simulate(plant):
    traj = "T2"
    table = parse_gain_table(pd.DataFrame(EVAL_TABLE), "ctc", skip_invalid=True)
    assert table.valid.tolist() == [True, True, True, False]
    res = evaluate("ctc", table, trajectories=(traj,), dms=EVAL_DMS, plant=plant, params=EVAL_PARAMS,
                   lanes=64)
    rows = res.to_dict("records")
    assert res.attrs["rollouts"] == 3 * len(EVAL_DMS)
    assert [(r["gain_id"], r["trajectory"], r["dm"]) for r in rows] == \
        [(i, traj, dm) for i in range(4) for dm in EVAL_DMS]
    stable = 0
    for row in rows:
        i = row["gain_id"]
        if i == 3:
            assert row["failure"] == "skipped" and not row["stable"]
            continue
        for k, v in EVAL_TABLE.items():  # the row echoes the table's own values
            for col in ([f"{k}_x", f"{k}_y"] if k == "kd" else [k]):
                assert row[col] == float(v[i]), (i, col)
        single = bj.simulate("ctc", traj, params=EVAL_PARAMS, plant=plant, dm=row["dm"],
                             gains=_table_gains(i))
        assert single.stable == row["stable"], (i, row["dm"], single.failure)
        assert single.failure == row["failure"]
        got = [row["iae_x"], row["iae_y"], row["isv_1"], row["isv_2"]]
        if row["stable"]:
            stable += 1
            # simulate runs through the same batched program: equal to the last bit.
            assert got == np.concatenate([single.iae, single.isv]).tolist()
        else:
            assert got == [float("inf")] * 4
    # the two design rows hold both payloads (and the weak one the empty robot); the weak
    # row falls with the payload
    assert stable >= 5
    assert not rows[2 * len(EVAL_DMS) + 1]["stable"]


def test_eval_refuses_bad_rows_by_row_and_line(tmp_path):
    frame = _gain_frame()
    frame.loc[1, "beta"] = -2.0
    path = tmp_path / "g.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(bj.GainError, match=r"row 2 \(line 3\), column beta.*>= 0"):
        parse_gain_table(read_table(path), "smc-bs")
    frame.loc[1, "beta"] = float("nan")
    frame.to_csv(path, index=False)
    with pytest.raises(bj.GainError, match=r"row 2 \(line 3\), column beta.*finite|row 2 \(line 3\), column beta.*number"):
        parse_gain_table(read_table(path), "smc-bs")
    table = parse_gain_table(read_table(path), "smc-bs", skip_invalid=True)
    assert table.valid.tolist() == [True, False, True] and 1 in table.problems


def test_a_parquet_gain_table_is_read_cell_by_cell_as_pandas_gives_it(tmp_path):
    # float columns (their cells NumPy floats), a bad value in the second row, and the
    # first bad cell of a row is the one reported, in column order
    frame = _gain_frame().astype(float)
    frame.loc[1, "k"] = -1.0
    frame.loc[1, "gamma_x"] = float("inf")
    frame.loc[2, "eps"] = 0.0
    path = tmp_path / "g.parquet"
    frame.to_parquet(path)
    table = parse_gain_table(read_table(path), "smc-bs", skip_invalid=True)
    assert table.valid.tolist() == [True, False, False]
    assert "row 2 (line 3), column k: value" in table.problems[1] and ">= 0" in table.problems[1]
    assert "column eps" in table.problems[2] and "> 0" in table.problems[2]
    np.testing.assert_array_equal(table.values["beta"][:, 0], frame["beta"].to_numpy())
    np.testing.assert_array_equal(table.values["k"][0], [frame["k"].iloc[0]] * 2)


@pytest.mark.parametrize("drop,extra,pattern", [
    ("eps", None, "missing column eps"),
    (None, "zeta", "unknown column"),
    ("gamma_y", None, "missing column gamma_y"),
])
def test_eval_refuses_bad_columns(drop, extra, pattern):
    frame = _gain_frame()
    if drop:
        frame = frame.drop(columns=[drop])
    if extra:
        frame[extra] = 1.0
    with pytest.raises(bj.GainError, match=pattern):
        parse_gain_table(frame, "smc-bs")


def test_cli_eval_exit_codes(tmp_path):
    good = tmp_path / "g.csv"
    _gain_frame().to_csv(good, index=False)
    out = tmp_path / "r.csv"
    assert main(["eval", "--controller", "smc-bs", "--gains", str(good), "--plant", "rigid",
                 "--trajectories", "T2", "--dm", "0", "--no-progress", "--out", str(out)]) == 0
    frame = pd.read_csv(out)
    assert list(frame.columns[:3]) == ["gain_id", "trajectory", "dm"] and len(frame) == 3
    assert {"iae_x", "iae_y", "isv_1", "isv_2", "stable", "failure", "k_x", "k_y"} <= set(frame.columns)
    bad = tmp_path / "b.csv"
    frame = _gain_frame().astype(object)
    frame.loc[2, "k"] = "abc"
    frame.to_csv(bad, index=False)
    assert main(["eval", "--controller", "smc-bs", "--gains", str(bad), "--out", str(out)]) == 2


def test_sweep_seed_determinism_across_chunk_sizes(tmp_path):
    cfg = dict(plant="rigid", trajectories=["T2", "T3"])
    a = run_sweep("ctc", tmp_path / "a", samples=7, seed=5, config={**cfg, "chunk": 3}, progress=False)
    b = run_sweep("ctc", tmp_path / "b", samples=7, seed=5, config={**cfg, "chunk": 7}, progress=False)
    ra = pd.read_parquet(tmp_path / "a" / "results.parquet")
    rb = pd.read_parquet(tmp_path / "b" / "results.parquet")
    pd.testing.assert_frame_equal(ra, rb, check_exact=True)
    assert a.attrs["failure_rate"] == b.attrs["failure_rate"]
    pd.testing.assert_frame_equal(a, ra, check_exact=True)
    c = run_sweep("ctc", tmp_path / "c", samples=7, seed=6, config={**cfg, "chunk": 3}, progress=False)
    rc = pd.read_parquet(tmp_path / "c" / "results.parquet")
    assert not np.allclose(rc["dm"], ra["dm"])
    del c
    # Sampled values follow the documented ranges.
    assert ra["dm"].between(0, 0.816).all()
    assert ra["k_t"].between(0.8 * float(P.k_t), 1.2 * float(P.k_t)).all()
    assert np.allclose(ra["Gfc"] / ra["Gfs"], float(P.Gfc) / float(P.Gfs))


def test_sweep_resume_equals_uninterrupted(tmp_path):
    cfg = dict(plant="rigid", trajectories=["T1", "T4"], chunk=2)
    run_sweep("smc", tmp_path / "full", samples=6, seed=2, config=cfg, progress=False)
    full = (tmp_path / "full" / "results.parquet").read_bytes()
    part = tmp_path / "part"
    run_sweep("smc", part, samples=6, seed=2, config=cfg, progress=False)
    # An interruption loses at most the chunk in progress: remove the last two and resume.
    for f in sorted((part / "chunks").glob("part-*.parquet"))[1:]:
        f.unlink()
    (part / "results.parquet").unlink()
    run_sweep("smc", part, samples=6, seed=2, config=cfg, progress=False)
    assert (part / "results.parquet").read_bytes() == full


def test_sweep_refuses_changed_command(tmp_path):
    cfg = dict(plant="rigid", trajectories=["T2"], chunk=2)
    run_sweep("smc", tmp_path / "s", samples=2, seed=1, config=cfg, progress=False)
    with pytest.raises(bj.ConfigError, match="seed"):
        run_sweep("smc", tmp_path / "s", samples=2, seed=9, config=cfg, progress=False)
    with pytest.raises(bj.ConfigError, match="stiffness"):
        run_sweep("smc", tmp_path / "s", samples=2, seed=1, config={**cfg, "stiffness": 0.1}, progress=False)


def test_sweep_config_validation(tmp_path):
    with pytest.raises(bj.ConfigError, match="unknown key"):
        load_config(None, {"mass": 0.1})
    with pytest.raises(bj.ConfigError, match="payload"):
        load_config(None, {"payload": [0.5, 0.1]})
    with pytest.raises(bj.ConfigError, match="masses"):
        load_config(None, {"masses": 1.5})
    f = tmp_path / "c.toml"
    f.write_text("stiffness = 0.05\ntrajectories = ['T2']\n")
    assert load_config(f)["stiffness"] == 0.05


def test_sample_parameters_independent_of_range():
    cfg = load_config()
    whole = sample_parameters(P, cfg, 11, 0, 10)
    tail = sample_parameters(P, cfg, 11, 4, 10)
    for k in whole:
        np.testing.assert_array_equal(whole[k][4:], tail[k])


def test_sensor_quantization_and_noise_are_deterministic():
    plant = bj.make_plant(P, "rigid", 0.0)
    sensed = bj.SensedPlant(plant, quantum=1e-3, noise=0.0)
    m = sensed.measure(np.array([0.01234, 0.04567, 0.0, 0.0]))
    np.testing.assert_allclose(m.P, [0.012, 0.046], atol=1e-15)
    noisy = bj.SensedPlant(plant, noise=1e-4, key=jax.random.PRNGKey(3))
    a = noisy.measure_at(0.01, np.array([0.0, 0.04, 0.0, 0.0]))
    b = noisy.measure_at(0.0105, np.array([0.0, 0.04, 0.0, 0.0]))
    c = noisy.measure_at(0.0115, np.array([0.0, 0.04, 0.0, 0.0]))
    np.testing.assert_array_equal(a.P, b.P)  # held over 1 ms
    assert not np.allclose(a.P, c.P)


SHARD_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, pandas as pd
    import jax
    import biglide_jax as bj
    from biglide_jax.studies._eval import evaluate, parse_gain_table
    # The elastic plant at damping ratio 0.6: stable, lightly damped runs, where rounding
    # differences between programs would show (they did, at 1e-4, with an SPMD jit).
    p = bj.paper_params()
    p = p.replace(zeta_t=0.6, b_t=bj.calibrate_damping(p, 0.6))
    frame = pd.DataFrame({"kp": [300.0, 200.0, 450.0, 250.0, 350.0], "kd": [30.0, 20.0, 40.0, 25, 35],
                          "ki": [1000.0, 400.0, 2000.0, 700.0, 1500.0]})
    res = evaluate("ctc", parse_gain_table(frame, "ctc"), trajectories=("T1", "T2", "T3"),
                   dms=(0.0, 0.4), params=p, lanes=4)
    print(json.dumps({"devices": len(jax.devices()), "rows": res.to_dict("records")}))
""")


def _start_devices(n):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
    return subprocess.Popen([sys.executable, "-c", SHARD_SCRIPT], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc):
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_sharded_equals_unsharded():
    # one device per core of the 2-core machine (more devices than cores hung XLA's CPU
    # runtime in the fast engine's program: sim/_runner.py); the two processes at once,
    # since each spends most of its time compiling on one core
    procs = [_start_devices(1), _start_devices(2)]
    try:
        one, two = (_result(p) for p in procs)
    finally:  # neither outlives the test when the other fails or times out
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert one["devices"] == 1 and two["devices"] == 2
    assert one["rows"] == two["rows"]
    assert {r["engine"] for r in one["rows"]} >= {"fixed 2 ms"}
