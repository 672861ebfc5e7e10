"""The `biglide` command: interfaces other tools rely on, and clean errors on bad input."""

import csv
import json
import os
import shlex
import subprocess
import sys

import jax
import pytest

import biglide_jax as bj
from biglide_jax.cli import CACHE_ENV, MIN_COMPILE_TIME_ENV, main, use_compilation_cache


def _last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_params_json_has_every_model_name(capsys):
    assert main(["params", "--json"]) == 0
    data = _last_json(capsys)
    for name in ("a", "m", "m1", "m2", "ms1", "ms2", "J1", "J2", "g", "m_a", "b", "k_t", "b_t",
                 "Gfs", "Gfc", "vs", "v_eps"):
        assert isinstance(data[name], float)
    assert data["J1"] == pytest.approx(2.22643e-4)


def test_params_table_marks_assumptions_with_units(capsys):
    assert main(["params"]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines() if line and line.split()[0] in bj.PARAM_NAMES}
    assert set(lines) == set(bj.PARAM_NAMES)
    assert "assumption*" in lines["m_a"] and "N/m" in lines["k_t"] and "calibrated*" in lines["k_t"]
    assert "paper " in lines["m1"] and "*" not in lines["m1"]


def test_params_file_round_trip(tmp_path, capsys):
    assert main(["params", "--json"]) == 0
    data = _last_json(capsys)
    data["m_a"] = 0.3
    f = tmp_path / "p.json"
    f.write_text(json.dumps(data))
    assert main(["params", "--json", "--params", str(f)]) == 0
    assert _last_json(capsys)["m_a"] == 0.3


def test_modes_json_reports_calibrated_lower_mode(capsys):
    assert main(["modes", "--json"]) == 0
    data = _last_json(capsys)
    assert abs(data["modes_rad_s"][0] - 29.0) <= 0.1
    assert data["pose"] == [0.0, 0.04] and data["dm"] == 0.0 and data["k_t"] > 0


def test_modes_map_prints_table(capsys, tmp_path):
    assert main(["modes", "--map", "--map-plot", str(tmp_path / "m.png")]) == 0
    out = capsys.readouterr().out
    assert "lower elastic mode" in out and (tmp_path / "m.png").stat().st_size > 1000


@pytest.mark.parametrize("argv,pattern", [
    (["modes", "--pose", "0,0.08"], "outside the workspace"),
    (["modes", "--dm", "-1"], "dm"),
    (["simulate", "--trajectory", "T9"], "unknown trajectory"),
    (["simulate", "--gains", '{"k": -1}'], "must be >= 0"),
    (["simulate", "--gains", '{"kp": 1}'], "unknown gain key"),
    (["simulate", "--gains", "{not json"], "not valid JSON"),
    (["simulate", "--from=0,0.04", "--to=0,0.069"], "outside the workspace"),
    (["simulate", "--omega", "20"], "omega_r/2"),
    (["simulate", "--dm", "-0.2"], "payload"),
    (["reproduce", "--tuned", "no/such/dir"], "does not exist"),
    (["simulate", "--dtype", "float32", "--engine", "adaptive"], "needs the fast engine"),
    (["reproduce", "--dtype", "float32"], "needs the fast engine"),
    (["tune", "--dtype", "float32", "--engine", "adaptive"], "fast engine"),
    (["tune", "--gradient-rtol", "0.5"], "gradient tolerance 0.5 must be a number in (0, 0.01]"),
    (["simulate", "--rtol=-1e-6"], "rtol = -1e-06 must be a number in (0, 1)"),
])
def test_bad_input_exits_2_with_message(argv, pattern, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert pattern in err and "Traceback" not in err


def test_bad_params_file(tmp_path, capsys):
    f = tmp_path / "p.toml"
    f.write_text("m_a = 0.9\n")
    assert main(["params", "--params", str(f)]) == 2
    assert "m_a" in capsys.readouterr().err


def test_simulate_json_interface(capsys, tmp_path):
    argv = ["simulate", "--plant", "rigid", "--controller", "ctc", "--from=-0.02,0.045", "--to=0.03,0.055",
            "--move-time", "0.8", "--horizon", "1.5", "--dm", "0.3", "--json"]
    assert main(argv + ["--plot", str(tmp_path / "f.png"), "--save", str(tmp_path / "s.csv")]) == 0
    data = _last_json(capsys)
    for k in ("iae_x", "iae_y", "isv_1", "isv_2"):
        assert data[k] > 0
    assert data["stable"] is True and data["failure"] == ""
    assert (tmp_path / "f.png").stat().st_size > 1000
    assert (tmp_path / "s.csv").read_text().startswith("t,x,y,x_ref,y_ref,Gamma_1,Gamma_2")


def test_simulate_in_float32_says_so(capsys):
    # the rigid unloaded ctc run is verified from its single-precision run (sim/_engine.py, 4.)
    argv = ["simulate", "--plant", "rigid", "--controller", "ctc", "--trajectory", "T1", "--json"]
    assert main(argv + ["--dtype", "float32"]) == 0
    single = _last_json(capsys)
    assert main(argv) == 0
    double = _last_json(capsys)
    assert single["engine"] == "fixed 2 ms float32" and double["engine"] == "fixed 2 ms"
    assert single["iae_x"] != double["iae_x"]
    assert single["isv_1"] == pytest.approx(double["isv_1"], rel=1e-4)


def test_simulate_failure_reported_not_crashing(capsys):
    argv = ["simulate", "--plant", "rigid", "--controller", "ctc", "--from=-0.02,0.045", "--to=0.03,0.055",
            "--move-time", "0.8", "--horizon", "1.5", "--dm", "0.816", "--start", "rest", "--json"]
    assert main(argv) == 0
    data = _last_json(capsys)
    assert data["stable"] is False and data["failure"] == "low_singularity"
    assert data["iae_x"] is None and 0 < data["t_end"] < 1.5
    assert all(v == v for v in data["until_failure"].values())  # no NaN


def test_console_script_no_traceback():
    out = subprocess.run([sys.executable, "-m", "biglide_jax.cli", "modes", "--pose", "0,0.08"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "outside the workspace" in out.stderr and "Traceback" not in out.stderr


def test_the_executable_ends_with_its_output_complete(tmp_path):
    # biglide's executable (cli.run) ends the process at once after the command: what
    # the command printed to a pipe must all be there, and a reader that goes away early
    # gets no traceback
    full = subprocess.run([sys.executable, "-m", "biglide_jax.cli", "params"],
                          capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr
    names = [line.split()[0] for line in full.stdout.splitlines()[1:] if line.strip()]
    assert len(names) > 20 and "a" in names
    assert full.stdout.endswith("\n")
    cut = subprocess.run(f"{shlex.quote(sys.executable)} -m biglide_jax.cli params | head -n 1",
                         shell=True, capture_output=True, text=True, timeout=300)
    assert cut.stdout.startswith("name") and "Traceback" not in cut.stderr


def test_import_leaves_matplotlib_backend_alone():
    """Importing the package chooses no matplotlib backend: the user's (here svg) stays."""
    code = "import biglide_jax, matplotlib; print(matplotlib.get_backend())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, MPLBACKEND="svg"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "svg"


def test_bench_is_not_a_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 2 and "invalid choice: 'bench'" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_writes_everything(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--no-progress", "--capacity-iters", "2"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    # the paper's five controllers and, beyond the paper, the elastic-aware laws, each on
    # T1-T4 x dm in {0, 0.816}
    expected = list(bj.PAPER_CONTROLLERS) + list(bj.ELASTIC_CONTROLLERS)
    assert [r["controller"] for r in rows] == [c for c in expected for _ in range(8)]
    assert list(rows[0])[:9] == ["controller", "trajectory", "dm", "iae_x", "iae_y", "isv_1", "isv_2",
                                 "stable", "failure"]
    assert len(list(tmp_path.glob("*.png"))) >= 4
    assert "## The paper's claims" in (tmp_path / "report.md").read_text()


@pytest.mark.parametrize("jax_dir, setting, expected", [
    ("/users/own", None, None),          # JAX's own variable: JAX reads it, nothing set
    (None, "off", None),                 # turned off
    (None, "{tmp}/mine", "{tmp}/mine"),  # a directory of the user's choice
    (None, None, "{tmp}/xdg/biglide-jax/xla"),  # the default, under XDG_CACHE_HOME
])
def test_commands_keep_compiled_programs(monkeypatch, tmp_path, jax_dir, setting, expected):
    before = jax.config.jax_compilation_cache_dir
    min_before = jax.config.jax_persistent_cache_min_compile_time_secs
    for name, value in (("JAX_COMPILATION_CACHE_DIR", jax_dir), (CACHE_ENV, setting)):
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, value.format(tmp=tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(MIN_COMPILE_TIME_ENV, raising=False)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    try:
        use_compilation_cache()
        got = jax.config.jax_compilation_cache_dir
        assert got == (before if expected is None else expected.format(tmp=tmp_path))
        # where the command keeps the programs it keeps every one, the small ones too;
        # where the user's JAX setting rules, it is left alone
        kept_all = jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
        assert kept_all == (expected is not None)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_before)


def test_a_users_minimum_compile_time_is_kept(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir
    min_before = jax.config.jax_persistent_cache_min_compile_time_secs
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "mine"))
    monkeypatch.setenv(MIN_COMPILE_TIME_ENV, "2")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        use_compilation_cache()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 2.0
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_before)
