"""The example notebook runs top to bottom in a real kernel of this environment and shows what it says."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import AsyncKernelManager
from nbclient import NotebookClient

import vtdata

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "explore_store.ipynb"


def _kernel_manager(tmp: Path) -> AsyncKernelManager:
    """A kernel of THIS interpreter (not whatever ``python3`` kernelspec a user registered elsewhere)."""
    spec = tmp / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "vtdex test kernel", "language": "python",
    }))
    ksm = KernelSpecManager(kernel_dirs=[str(tmp / "kernels")])
    return AsyncKernelManager(kernel_name="python3", kernel_spec_manager=ksm)


def _outputs(cell) -> list[dict]:
    return cell.get("outputs", [])


def _html(cell) -> str:
    return "".join(o.get("data", {}).get("text/html", "") for o in _outputs(cell))


def _text(cell) -> str:
    return "".join(o.get("text", "") + o.get("data", {}).get("text/plain", "") for o in _outputs(cell))


def _pngs(cell) -> int:
    return sum("image/png" in o.get("data", {}) for o in _outputs(cell))


def test_committed_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= 5


def test_notebook_executes(tmp_path, monkeypatch):
    # Keep everything the kernel writes under tmp_path: the synthetic store (tempfile honours TMPDIR),
    # connection files and IPython's profile/history.
    for var, sub in (("TMPDIR", "tmp"), ("JUPYTER_RUNTIME_DIR", "runtime"), ("IPYTHONDIR", "ipython")):
        (tmp_path / sub).mkdir()
        monkeypatch.setenv(var, str(tmp_path / sub))
    monkeypatch.delenv("VTDEX_STORE", raising=False)
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=120, km=_kernel_manager(tmp_path),
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the cell on any error
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert not [o for c in code for o in _outputs(c) if o.get("output_type") == "error"]

    stores = list((tmp_path / "tmp").glob("vtdex_explore_*/store"))
    assert len(stores) == 1, "the notebook builds its synthetic store in a temporary directory"
    ds = vtdata.open(stores[0])
    ids = ds.sessions.index.tolist()
    assert len(ids) == 3

    by_source = {c.source.splitlines()[-1].strip(): c for c in code}
    dataset = _html(by_source["ds"])
    assert "vtdex Dataset" in dataset and all(sid in dataset for sid in ids)
    assert f"{len(ids)} sessions, {len(ds)} frames" in dataset
    view = _html(by_source["view"])
    assert ids[0] in view and view.count("data:image/jpeg;base64,") == 8 and "data:image/png;base64," in view
    assert f"Session {ids[0]}" in _text(by_source["view"])  # the text repr printed above it
    assert sum(_pngs(c) for c in code) >= 4  # plot.session, activation bars, stream, random-access image
    assert _pngs(next(c for c in code if "vtdata.plot.session(" in c.source)) == 1
    assert "(64, 64, 3) uint8" in _text(next(c for c in code if "ds.image(sid, i)" in c.source))
    assert "train frames" in _text(next(c for c in code if "pads_in_contact\"] =" in c.source))
    ds.close()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
