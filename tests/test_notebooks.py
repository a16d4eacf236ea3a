"""Every notebooks/*.ipynb runs from top to bottom without an error.

Convention for notebooks (01_quickstart.ipynb is the example to follow):
- Name them NN_topic.ipynb; commit them without outputs; no absolute paths of any machine.
- They are executed here with the working directory notebooks/, by a kernel running the Python of
  this test run (ipykernel from the `notebooks` extra), with TEMPJAX_QUICK=1 in the environment:
  a notebook reads it (`os.environ.get("TEMPJAX_QUICK") == "1"`) and shrinks its inputs so that it
  runs in well under its time limit.
- The time limit of the whole notebook is `metadata["tempjax"]["timeout"]` seconds (default 120).
- A notebook that needs the shared data reads its folder from the environment variable TEMPJAX_DATA
  (set here to the folder the `data` fixture uses) and declares
  `metadata["tempjax"]["needs_data"] = true`, so that it is skipped where the data is absent.
- Figures use matplotlib (MPLBACKEND=Agg here, so nothing opens a window).
"""
import asyncio
import json
import sys

import pytest

from conftest import ROOT, data_dir

NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
DEFAULT_TIMEOUT = 120


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.name for path in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat", reason="needs the 'notebooks' extra")
    nbclient = pytest.importorskip("nbclient", reason="needs the 'notebooks' extra")
    pytest.importorskip("ipykernel", reason="needs the 'notebooks' extra")
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    notebook = nbformat.read(path, as_version=4)
    settings = notebook.metadata.get("tempjax", {})
    if settings.get("needs_data") and not data_dir().is_dir():
        pytest.skip(f"{path.name} needs the shared data at {data_dir()} (set TEMPJAX_DATA)")
    monkeypatch.setenv("TEMPJAX_QUICK", "1")
    monkeypatch.setenv("TEMPJAX_DATA", str(data_dir()))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    timeout = settings.get("timeout", DEFAULT_TIMEOUT)

    # A kernel of this very interpreter, whatever kernels the machine has installed.
    spec = tmp_path / "kernels" / "tempjax-test"
    spec.mkdir(parents=True)
    spec.joinpath("kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "tempjax test", "language": "python"}))
    manager = AsyncKernelManager(
        kernel_name="tempjax-test",
        kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(spec.parent)]))
    client = nbclient.NotebookClient(notebook, km=manager, timeout=timeout,
                                     resources={"metadata": {"path": str(path.parent)}})
    try:
        asyncio.run(asyncio.wait_for(client.async_execute(), timeout))
    except asyncio.TimeoutError:
        pytest.fail(f"{path.name} did not finish within {timeout} s")
