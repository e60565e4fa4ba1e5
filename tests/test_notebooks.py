"""Every notebook executes and writes its figures (so they never rot)."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
SHARED_DATA = ROOT.parent / "shared" / "data"
NEEDS_SHARED = {"06_your_own_recordings", "07_keypoints_to_angles"}  # run on the real recordings in ../shared/data


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes_and_writes_figures(path, tmp_path, monkeypatch):
    if path.stem in NEEDS_SHARED and not SHARED_DATA.exists():
        pytest.skip(f"{path.stem} needs the shared recordings at {SHARED_DATA}")
    monkeypatch.setenv("JAXHAND_FIGURES", str(tmp_path))
    monkeypatch.setenv("JAXHAND_DATA", str(SHARED_DATA))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    figs = list(tmp_path.glob("*.png"))
    assert figs and all(f.stat().st_size > 5_000 for f in figs)


def test_there_are_seven_notebooks():
    assert len(NOTEBOOKS) == 7
