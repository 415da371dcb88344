"""Every notebook executes top to bottom (in quick mode, JAXFLOCK_QUICK=1)."""

import pathlib

import pytest

pytestmark = pytest.mark.slow

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert [p.name for p in NOTEBOOKS] == [
        "01_quickstart.ipynb",
        "02_train_ppo.ipynb",
        "03_pybullet_parity.ipynb",
        "04_paper_results.ipynb",
        "05_your_own_approach.ipynb",
    ]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("JAXFLOCK_QUICK", "1")
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "3")
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit notebooks without outputs"
    # execute() raises CellExecutionError on the first failing cell
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code)  # every cell ran, none was skipped
    shown = [o for c in code for o in c.outputs if o.output_type in ("display_data", "execute_result", "stream")]
    assert shown, "the notebook showed nothing"
    assert (tmp_path / "runs").is_dir()  # it wrote its results where it says
