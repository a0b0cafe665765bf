"""The notebooks execute (nbclient, small sizes) and are stored without outputs."""

from pathlib import Path

import nbformat
import pytest

NB_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
SMALL_ENV = {"TORSION_JAX_NB_SAMPLES": "512", "TORSION_JAX_NB_MC": "128", "TORSION_JAX_NB_SMALL": "1",
             "TORSION_JAX_NB_DIR": str(NB_DIR), "MPLBACKEND": "Agg"}


def test_three_notebooks_present():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_modes_and_sensitivities.ipynb", "02_design_sweep_and_tolerances.ipynb",
            "03_fit_rdu1_campaign.ipynb", "04_your_own_data.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has stored outputs"


# Every notebook runs in the default set, on its small sizes. The fit notebook takes 63 s alone (2026-12-21, most of it
# the fit's compilation) and passed 120 s in a CI run beside a diagnosis: the cell timeout (900 s) guards against a
# hang, it is no speed test.


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: getattr(p, "stem", str(p)))
def test_notebook_executes(path, tmp_path, monkeypatch):
    from nbclient import NotebookClient

    for k, v in SMALL_ENV.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on any failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    # the original file is untouched (no outputs written back)
    assert all(c.outputs == [] for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code")
