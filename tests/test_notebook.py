"""notebooks/quickstart.ipynb runs top to bottom."""
from __future__ import annotations

from conftest import REPO


def test_quickstart_notebook_executes():
    import nbformat
    from nbclient import NotebookClient
    path = REPO / "notebooks" / "quickstart.ipynb"
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    assert any("points" in o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
