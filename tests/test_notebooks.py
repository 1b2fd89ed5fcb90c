"""Execute every notebook in ``notebooks/`` with small sample sizes; any cell error fails.

Each notebook runs from a temporary copy (the committed file and its saved outputs are left
untouched) with ``HSVJAX_NOTEBOOK_SMALL=1``, which the notebooks read to shrink their ensembles,
and a 900 s limit per cell. Skipped when nbclient, nbformat or ipykernel is not installed.
"""

import pathlib
import shutil

import jax
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

pytestmark = pytest.mark.slow  # each notebook runs in a kernel of its own (a subprocess)

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes(path, tmp_path, monkeypatch):
    copy = tmp_path / path.name
    shutil.copyfile(path, copy)
    nb = nbformat.read(copy, as_version=4)
    # The kernel inherits this process's environment.
    monkeypatch.setenv("HSVJAX_NOTEBOOK_SMALL", "1")
    cache = jax.config.jax_compilation_cache_dir  # share conftest's compilation cache, if any
    if cache:
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    kernel = nb.metadata.get("kernelspec", {}).get("name", "python3")
    client = nbclient.NotebookClient(
        nb, timeout=900, kernel_name=kernel, resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError, with the cell and traceback, on any error
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors
