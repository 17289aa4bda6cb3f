"""The committed notebooks: one papermill parameters cell of literals each, nothing injected, no
errors, paired with a jupytext text form that has the same cells, and settable with ``papermill -p``."""
import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jupytext
import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def _cells(nb) -> list[tuple]:
    return [(c.cell_type, c.source.strip(), tuple(c.get("metadata", {}).get("tags", []))) for c in nb.cells]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_cells(path):
    nb = json.loads(path.read_text())
    tags = [c.get("metadata", {}).get("tags", []) for c in nb["cells"]]
    assert sum("parameters" in t for t in tags) == 1
    # an injected cell (papermill -p) would pin its profile and override GARNET_PROFILE under nbval
    assert not any("injected-parameters" in t for t in tags)
    code = "".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    assert "sys.path" not in code and 'os.environ.get("GARNET_PROFILE"' in code
    errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_parameters_cell_holds_only_literals(path):
    """papermill injects its values *after* the parameters cell: anything computed inside it would
    ignore them. Only ``NAME = <literal>`` (and PROFILE's environment default) may stand there."""
    nb = nbformat.read(path, as_version=4)
    (cell,) = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    for node in ast.parse(cell.source).body:
        assert isinstance(node, ast.Assign) and len(node.targets) == 1, ast.unparse(node)
        name = node.targets[0].id
        assert name.isupper(), f"parameter {name} should be UPPER_CASE"
        if name == "PROFILE":
            assert ast.unparse(node.value) == "os.environ.get('GARNET_PROFILE', 'cpu')"
        else:
            ast.literal_eval(node.value)  # raises ValueError for anything computed


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_and_its_text_form_agree(path):
    text = path.with_suffix(".py")
    assert text.exists(), f"{path.name} has no paired {text.name}: run `make sync`"
    nb, py = nbformat.read(path, as_version=4), jupytext.read(text)
    assert _cells(nb) == _cells(py), f"{path.name} and {text.name} disagree: edit one, then run `make sync`"
    assert nb.metadata.get("jupytext", {}).get("formats") == "ipynb,py:percent"


def test_there_are_notebooks():
    numbers = [int(p.name[:2]) for p in NOTEBOOKS]
    # the workbook's order: 01 data, 02 unprojection, 03 training, 04 segmentation, 05 policy, 06 noise, ...
    assert numbers[:4] == [1, 2, 3, 4] and len(set(numbers)) == len(numbers), \
        f"notebooks must be numbered 01, 02, 03, 04, ... once each, got {[p.name for p in NOTEBOOKS]}"
    # notebooks are their own source: no script of the project writes or builds notebooks
    writers = re.compile(r"nbformat\.(write|v4\.new_notebook)|jupytext\.write|new_(code|markdown)_cell")
    scripts = [p for d in ("garnet_lib", "tools", "tests") for p in (ROOT / d).rglob("*.py")]
    assert len(scripts) > 20
    assert not [p.name for p in scripts if p.name != Path(__file__).name and writers.search(p.read_text())]


def test_papermill_parameters_take_effect(tmp_path):
    """``papermill -p`` on notebook 03 (smoke, in a temporary cache): the iteration counts printed by
    the cell after the parameters are the injected ones, and the models trained that many steps."""
    out = tmp_path / "03.ipynb"
    env = dict(os.environ, GARNET_CACHE=str(tmp_path / "cache"), GARNET_FIGURES=str(tmp_path / "figures"),
               MPLBACKEND="Agg", GARNET_PROFILE="cpu")  # -p PROFILE smoke must win over the environment
    args = [sys.executable, "-m", "papermill", "--kernel", "garnet", str(ROOT / "notebooks" / "03_recurrent_training.ipynb"),
            str(out), "-p", "PROFILE", "smoke", "-p", "ITERATIONS", "2",
            "-p", "PRETRAIN_DEPTH", "0", "-p", "TUNE", "False", "-p", "EVAL_WALKS", "1",
            "-y", '{"MODELS": ["grnn", "lstm"], "MULTI_ONLY": [], "BASELINE_MAX_ITERATIONS": {"lstm": 3}}']
    r = subprocess.run(args, capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    nb = nbformat.read(out, as_version=4)
    text = "\n".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "stream")
    assert "smoke: grid 16^3" in text
    assert ("iterations: ours 2 (held-out IoU checked every 1); baselines until the held-out IoU stops improving, "
            "at most {'lstm': 3}") in text
    assert "depthnet pretraining 0; tuning off" in text
    hist = {p.parent.name.split("-")[2]: json.loads(p.read_text())
            for p in (tmp_path / "cache" / "checkpoints").glob("smoke-single-*/history.json")}
    assert sorted(hist) == ["grnn", "lstm"]
    assert len(hist["grnn"]["loss"]) == 2
    plateau = json.loads(next((tmp_path / "cache" / "checkpoints").glob("smoke-single-lstm-*/plateau.json")).read_text())
    assert plateau["rule"]["max_iterations"] == 3 and 1 <= plateau["stopped_at"] <= 3
    assert len(hist["lstm"]["loss"]) == plateau["stopped_at"]  # trained exactly to where the rule stopped
