"""The tutorial notebook runs from top to bottom, so that it never goes stale."""

import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "examples" / "tutorial.ipynb"


@pytest.mark.slow
def test_tutorial_notebook_executes(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    for name in ("simulation.png", "simulation.gif", "bode.png", "tune/gains.json", "sweep/results.parquet"):
        assert (tmp_path / name).is_file(), name
    texts = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "resonances:" in texts and "failure rate" in texts
