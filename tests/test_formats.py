"""Results in the user's formats: DataFrames from the studies' Python API, figures as png, pdf
or svg, time series as CSV or Parquet."""

import pandas as pd
import pytest

import biglide_jax as bj
from biglide_jax.cli import main
from biglide_jax.io._plotting import figure_path

SHORT = ["--plant", "rigid", "--controller", "ctc", "--from=-0.02,0.045", "--to=0.02,0.05",
         "--move-time", "0.4", "--horizon", "0.6"]


def test_figure_path_rules(tmp_path):
    assert figure_path(tmp_path / "f.svg").suffix == ".svg"
    assert figure_path(tmp_path / "f").suffix == ".png"
    assert figure_path(tmp_path / "f", "pdf").suffix == ".pdf"
    assert figure_path(tmp_path / "f.pdf", "pdf").suffix == ".pdf"
    with pytest.raises(bj.ConfigError, match="does not end in .svg"):
        figure_path(tmp_path / "f.pdf", "svg")
    with pytest.raises(bj.ConfigError, match="unknown format"):
        figure_path(tmp_path / "f.jpg")
    with pytest.raises(bj.ConfigError, match="unknown figure format"):
        figure_path(tmp_path / "f", "eps")


def test_simulate_save_by_extension_and_figure_format(tmp_path, capsys):
    csv, parquet, fig = tmp_path / "s.csv", tmp_path / "s.parquet", tmp_path / "fig"
    assert main(["simulate", *SHORT, "--save", str(csv), "--plot", str(fig), "--format", "pdf"]) == 0
    assert main(["simulate", *SHORT, "--save", str(parquet)]) == 0
    a, b = pd.read_csv(csv), pd.read_parquet(parquet)
    assert list(a.columns) == list(b.columns) == ["t", "x", "y", "x_ref", "y_ref", "Gamma_1", "Gamma_2"]
    pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-12)
    assert (tmp_path / "fig.pdf").read_bytes().startswith(b"%PDF")
    capsys.readouterr()
    assert main(["simulate", *SHORT, "--save", str(tmp_path / "s.txt")]) == 2
    assert "unknown format '.txt'" in capsys.readouterr().err


def test_modes_map_plot_svg(tmp_path):
    assert main(["modes", "--map-plot", str(tmp_path / "m"), "--format", "svg"]) == 0
    assert (tmp_path / "m.svg").read_bytes().startswith(b"<?xml")


def test_evaluate_returns_a_typed_dataframe():
    frame = pd.DataFrame({"kp": [300.0, -1.0], "kd": [30.0, 20.0], "ki": [1000.0, 400.0]})
    table = bj.parse_gain_table(frame, "ctc", skip_invalid=True)
    res = bj.evaluate("ctc", table, trajectories=("T2",), dms=(0.0, 0.3), plant="rigid", lanes=4)
    assert isinstance(res, pd.DataFrame) and len(res) == 4
    assert res["gain_id"].dtype == "int64" and res["dm"].dtype == "float64"
    assert res["stable"].dtype == bool and res["iae_x"].dtype == "float64"
    assert pd.api.types.is_string_dtype(res["trajectory"]) and pd.api.types.is_string_dtype(res["failure"])
    assert res["stable"].tolist() == [True, True, False, False]
    assert res["failure"].tolist() == ["", "", "skipped", "skipped"]
    assert res.attrs["rollouts"] == 2 and res.attrs["seconds"] > 0


def test_sweep_returns_its_results_with_the_summary(tmp_path):
    res = bj.run_sweep("ctc", tmp_path / "s", samples=2, seed=3, progress=False, fig_format="svg",
                       config={"plant": "rigid", "trajectories": ["T2"], "chunk": 2})
    pd.testing.assert_frame_equal(res, pd.read_parquet(tmp_path / "s" / "results.parquet"), check_exact=True)
    assert res.attrs["rollouts"] == 2 and "failure_rate" in res.attrs
    assert (tmp_path / "s" / "criteria.svg").is_file() and (tmp_path / "s" / "failure_map.svg").is_file()


def test_studies_refuse_an_unknown_figure_format_before_running(tmp_path):
    with pytest.raises(bj.ConfigError, match="unknown figure format 'eps'"):
        bj.reproduce(tmp_path / "r", fig_format="eps", progress=False)
    with pytest.raises(bj.ConfigError, match="unknown figure format 'eps'"):
        bj.run_tune(bj.TuneConfig(controller="ctc", plant="rigid"), tmp_path / "t", fig_format="eps")
    with pytest.raises(bj.ConfigError, match="unknown figure format 'eps'"):
        bj.run_sweep("ctc", tmp_path / "s", samples=1, fig_format="eps", progress=False)
    assert not any(tmp_path.iterdir())
