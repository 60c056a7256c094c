"""Every notebook in notebooks/ runs top to bottom in a fresh Jupyter kernel (nbclient), on the
checkout under test, and is committed without outputs.

Each notebook runs in a temporary directory (they write ``results/`` under the working
directory), with ``PYTHONPATH`` set so that the kernel imports this checkout's ``quadjax`` (checked:
the last cell added here prints ``quadjax.__file__``), ``MUJOCO_GL=egl`` on a machine without a
display (the video cells render headless) and the suite's quick CPU compiles (``XLA_FLAGS``,
tests/conftest.py, inherited by the kernel). docs/notebooks.md lists their measured times.
"""

from __future__ import annotations

import os
import time

import pytest

from conftest import PROJECT_DIR

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = PROJECT_DIR / "notebooks"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
# notebooks too long for the default suite's 10-minute budget (opt in with -m slow); what they
# show is covered in kind by tests/test_montecarlo.py (02), tests/test_tune.py (03),
# tests/test_ekf.py and tests/test_sensors.py (04) and by tests/test_faults.py and
# tests/test_dryden.py (05)
SLOW: set[str] = {"02_monte_carlo.ipynb", "03_gain_tuning.ipynb", "04_sensors_estimation.ipynb",
                  "05_faults_and_wind.ipynb"}
CHECK = "import quadjax\nprint('quadjax from', quadjax.__file__)"


def test_the_notebooks_are_there():
    expected = {"quickstart.ipynb", "01_custom_controller.ipynb", "02_monte_carlo.ipynb", "03_gain_tuning.ipynb",
                "04_sensors_estimation.ipynb", "05_faults_and_wind.ipynb"}
    assert expected <= set(NOTEBOOKS), sorted(expected - set(NOTEBOOKS))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name} cell {i} has outputs"
    assert "widgets" not in nb.metadata, f"{name} keeps widget state"


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(name, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(PROJECT_DIR), os.environ.get("PYTHONPATH")])))
    if not os.environ.get("DISPLAY"):
        monkeypatch.setenv("MUJOCO_GL", "egl")
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(CHECK))
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    start = time.perf_counter()
    client.execute()
    seconds = time.perf_counter() - start
    print(f"{name}: {seconds:.1f} s")
    printed = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream")
    assert str(PROJECT_DIR / "quadjax") in printed, f"the kernel imported another quadjax: {printed!r}"
    errors = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs if o.output_type == "error"]
    assert not errors
