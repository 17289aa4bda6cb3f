"""Unit tests of tools/lab_check.py's page judge on DOM snippets shaped like JupyterLab 4.6's (no browser)."""
import importlib.util
import sys
from types import SimpleNamespace
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "lab_check", Path(__file__).resolve().parents[1] / "tools" / "lab_check.py")
lab_check = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("lab_check", lab_check)   # dataclasses look the module up while it loads
_spec.loader.exec_module(lab_check)
judge_page = lab_check.judge_page

PNG = '<img src="data:image/png;base64,iVBORw0KGgo=">'
BUILD_DIALOG = (
    '<dialog aria-modal="true" class="lm-Widget jp-Dialog jp-ThemedContainer"><div class="lm-Widget lm-Panel '
    'jp-Dialog-content"><div class="lm-Widget jp-Dialog-header">Build Recommended</div><div class="lm-Widget '
    'jp-Dialog-body"><div>JupyterLab build is suggested:<br><pre>@plotly/dash-jupyterlab needs to be included '
    'in build</pre></div></div><div class="lm-Widget jp-Dialog-footer"><button class="jp-Dialog-button">'
    '<div class="jp-Dialog-buttonLabel">Cancel</div></button></div></div></dialog>')
NEWS_TOAST = (
    '<div class="Toastify__toast-container Toastify__toast-container--bottom-right jp-toastContainer"><div '
    'class="Toastify__toast Toastify__toast-theme--light Toastify__toast--default jp-Notification-Toast-default">'
    '<div role="alert" class="Toastify__toast-body"><div><div class="jp-toast-message">Would you like to get '
    'notified about official Jupyter news?</div><button title="Yes" class="jp-toast-button">Yes</button></div>'
    '</div></div></div>')


def output(inner, mime="image/png", kind="jp-RenderedImage"):
    return (f'<div class="lm-Widget jp-OutputArea jp-Cell-outputArea"><div class="lm-Widget lm-Panel '
            f'jp-OutputArea-child"><div class="lm-Widget jp-OutputPrompt jp-OutputArea-prompt"></div>'
            f'<div class="lm-Widget {kind} jp-OutputArea-output" data-mime-type="{mime}">{inner}</div></div></div>')


def page(*cell_outputs, extra="", name="01_data.ipynb", dirty=False):
    cells = "".join(f'<div class="lm-Widget jp-Cell jp-CodeCell jp-Notebook-cell">{o}</div>' for o in cell_outputs)
    cells = cells or '<div class="lm-Widget jp-Cell jp-MarkdownCell"><p>text</p></div>'
    tab_cls = "lm-TabBar-tab jp-mod-current" + (" jp-mod-dirty" if dirty else "")
    return (f'<html><head><style>.jp-OutputArea-output img {{}} .jp-Dialog {{}}</style>'
            f'<script>var s = "Error displaying widget";</script></head><body>'
            f'<img src="logo.svg" class="jp-JupyterIcon">'
            f'<ul><li class="{tab_cls}" title="Name: {name}\nPath: notebooks/{name}">'
            f'<div class="lm-TabBar-tabLabel">{name}</div></li></ul>'
            f'<div class="lm-Widget jp-MainAreaWidget jp-NotebookPanel"><div class="jp-Notebook">{cells}</div></div>'
            f'{extra}</body></html>')


def test_clean_page_with_a_figure_passes():
    v = judge_page(page(output(PNG), output(PNG)), notebook="01_data.ipynb")
    assert v.ok, v.problems
    assert (v.figures, v.cells, v.dialogs, v.widget_errors) == (2, 2, [], [])


def test_images_outside_outputs_and_css_or_script_text_do_not_count():
    v = judge_page(page())   # the logo <img>, the CSS selectors and the script string are not content
    assert v.figures == 0 and v.widget_errors == [] and v.dialogs == []
    assert v.problems == ["no figure"]
    assert judge_page(page(), need_figure=False).ok


def test_build_dialog_and_news_toast_are_found():
    v = judge_page(page(output(PNG), extra=BUILD_DIALOG + NEWS_TOAST))
    assert not v.ok
    assert any("Build Recommended" in d and d.startswith("dialog") for d in v.dialogs)
    assert any("official Jupyter news" in d and d.startswith("toast") for d in v.dialogs)
    assert len(v.dialogs) == 2


@pytest.mark.parametrize("inner, mime, kind", [
    ('<div class="jp-RenderedText">Error displaying widget: model not found</div>',
     "application/vnd.jupyter.widget-view+json", "jp-RenderedWidget"),
    ("Loading widget...", "application/vnd.jupyter.widget-view+json", "jp-RenderedWidget"),
    # untrusted notebook: JupyterLab falls back to the tqdm widget's text/plain
    ("<pre>visibility single:   0%|          | 0/24 [00:00&lt;?, ?it/s]</pre>", "text/plain", "jp-RenderedText"),
    ("<pre>evaluate:  40%|####      | 24/60 [00:12&lt;00:18, 2.0it/s]</pre>", "text/plain", "jp-RenderedText"),
])
def test_dead_widget_outputs_are_widget_errors(inner, mime, kind):
    v = judge_page(page(output(PNG), output(inner, mime, kind)))
    assert len(v.widget_errors) == 1, v.widget_errors
    assert v.problems == ["1 widget error(s)"]


def test_tqdm_on_stderr_and_plain_text_results_are_fine():
    bar = "<pre>evaluate: 100%|##########| 60/60 [00:12&lt;00:00, 4.9it/s]</pre>"
    v = judge_page(page(output(PNG), output(bar, "application/vnd.jupyter.stderr", "jp-RenderedText"),
                        output("<pre>(24, 3, 64, 64)</pre>", "text/plain", "jp-RenderedText")))
    assert v.ok, v.problems


def test_a_finished_text_bar_is_the_saved_final_line_not_a_dead_widget():
    """garnet_lib.progress saves each bar's last state as text/plain: n/n, 100%, elapsed."""
    bar = "<pre>train grnn/single: 100%|██████████| 750/750 [04:38&lt;00:00, 2.69it/s, loss=0.0734]</pre>"
    v = judge_page(page(output(PNG), output(bar, "text/plain", "jp-RenderedText")))
    assert v.ok, v.problems


def test_blank_or_login_page_is_not_rendered():
    assert judge_page("<html><body></body></html>").problems[0] == "notebook not rendered"
    login = ('<html><body><form action="/login"><input type="password" name="password">'
             '<button>Log in</button></form></body></html>')
    v = judge_page(login)
    assert v.login_page and "login page" in v.problems[0]


def test_wrong_tab_and_dirty_tab():
    v = judge_page(page(output(PNG), name="02_other.ipynb"), notebook="01_data.ipynb")
    assert any("no tab for 01_data.ipynb" in p for p in v.problems)
    v = judge_page(page(output(PNG), dirty=True), notebook="01_data.ipynb")
    assert v.ok and v.dirty == ["01_data.ipynb"]


def test_truncated_dom_still_reports_an_open_dialog():
    v = judge_page(page(output(PNG)).replace("</body></html>", "") + BUILD_DIALOG[:-len("</div></div></dialog>")])
    assert any("Build Recommended" in d for d in v.dialogs)


def test_tree_changes_fail_on_artifacts_and_warn_on_other_edits():
    before = {"git": {" M garnet_lib/a.py"}, "artifacts": set(), "hashes": {"nb": "1"}}
    after = {"git": {" M garnet_lib/a.py", " M garnet_lib/b.py", "?? notebooks/.virtual_documents/x.py"},
             "artifacts": {"notebooks/.ipynb_checkpoints"}, "hashes": {"nb": "2"}}
    fails, warns = lab_check.tree_changes(before, after)
    assert "left notebooks/.ipynb_checkpoints" in fails
    assert "modified nb" in fails
    assert any(".virtual_documents" in f for f in fails)
    assert warns == ["git status changed meanwhile:  M garnet_lib/b.py"]
    assert lab_check.tree_changes(before, before) == ([], [])



def _saved(n_code=3, executed=3, figure=True, error=False):
    """A saved notebook's JSON (a dict, as JupyterLab writes it): a title and ``n_code`` code cells."""
    cells = [{"cell_type": "markdown", "metadata": {}, "source": ["# title"]}]
    for i in range(n_code):
        outputs = []
        if figure and i == 0:
            outputs.append({"output_type": "display_data", "metadata": {},
                            "data": {"image/png": "iVBORw0KGgo=", "text/plain": ["<Figure>"]}})
        if error and i == n_code - 1:
            outputs.append({"output_type": "error", "ename": "ValueError", "evalue": "bad input", "traceback": []})
        cells.append({"cell_type": "code", "metadata": {}, "source": [f"x = {i}"], "outputs": outputs,
                      "execution_count": i + 1 if i < executed else None})
    return {"cells": cells, "metadata": {"jupytext": {"formats": "ipynb,py:percent"}}, "nbformat": 4,
            "nbformat_minor": 5}


def _pair(n_code=3):
    """Its jupytext pair, the percent-format text JupyterLab's jupytext saves beside it."""
    return "# %% [markdown]\n# # title\n" + "".join(f"\n# %%\nx = {i}\n" for i in range(n_code))


def test_a_saved_run_is_judged_from_the_file_and_its_pair():
    nb = _saved()
    stats, problems = lab_check.judge_saved(nb, _pair())
    assert stats == {"code_cells": 3, "executed": 3, "figures": 1, "errors": 0} and problems == []
    _, problems = lab_check.judge_saved(_saved(executed=1), _pair())
    assert problems == ["2 of 3 code cells not executed"]
    stats, problems = lab_check.judge_saved(_saved(figure=False, error=True), _pair())
    assert stats["errors"] == 1 and any("ValueError: bad input" in p for p in problems)
    assert "no figure saved" in problems
    _, problems = lab_check.judge_saved(nb, _pair(n_code=2))   # the pair kept an older version
    assert len(problems) == 1 and "out of sync" in problems[0] and "3 against 4 cells" in problems[0]
    _, problems = lab_check.judge_saved(nb, None)
    assert problems == ["the jupytext pair (.py) is missing after the save"]


class _FakeLab:
    """Stands for JupyterLab in run_check (no server): the run itself is faked below."""

    def __init__(self, root, tmp, env=None):
        self.root = root

    def start(self):
        pass

    def stop(self):
        pass

    def log_tail(self, n=30):
        return "(server log)"


LOST = "cells queued but the kernel idle for 30 s: the page's connection to the kernel was lost (prompts [])"


@pytest.mark.parametrize("failures, passes, retried", [
    ([LOST], True, True),                              # lost once: tried again, and said so
    ([LOST, LOST], False, True),                       # lost twice: the check fails
    (["the run did not finish within 600 s"], False, False),  # any other failure is final
])
def test_a_lost_kernel_connection_is_tried_once_more(monkeypatch, capsys, tmp_path, failures, passes, retried):
    """run_check on the committed notebook 02 (executed, its pair beside it), with the JupyterLab run
    replaced by one that fails as given, then leaves the copy as it was (saved)."""
    calls = []

    def fake_run(chromium, lab, rel, png, timeout=600.0):
        calls.append(rel)
        if len(calls) <= len(failures):
            raise RuntimeError(failures[len(calls) - 1])
        return {"seconds": 1.0, "prompts": []}

    monkeypatch.setattr(lab_check, "Lab", _FakeLab)
    monkeypatch.setattr(lab_check, "run_in_lab", fake_run)
    assert lab_check.run_check("chromium", tmp_path) is passes
    out = capsys.readouterr().out
    assert len(calls) == (min(len(failures) + 1, lab_check.RUN_TRIES) if failures[0] == LOST else 1)
    assert ("try 1 of 2" in out) is retried
    assert ("tried again after: cells queued" in out) is (passes and retried)
    assert out.count("FAIL run") == (0 if passes else 1)


class _Clock:
    """A fake ``time`` module: ``sleep`` moves ``time()`` on, nothing waits."""

    def __init__(self):
        self.t = 0.0

    def time(self):
        return self.t

    def sleep(self, s):
        self.t += s


def _kernels_at(t):
    """The REST /api/kernels answer at fake time t: none, busy, idle 0.6 s, busy again, then idle."""
    if t < 1.0:
        return []
    state = "busy" if t < 2.0 or 2.6 <= t < 3.0 else "idle"
    return [{"id": "k", "execution_state": state}]


_LAB = SimpleNamespace(base="http://127.0.0.1:1", token="t")   # a server's address: the REST calls are faked


def test_the_restart_waits_until_the_kernel_has_read_idle_for_the_settle_time(monkeypatch):
    """Idle from t = 3.0 on (an earlier idle spell of 0.6 s does not count): with a settle time of
    1 s it returns at 4.0, give or take one 0.2 s poll; a kernel that never settles is an error."""
    clock = _Clock()
    monkeypatch.setattr(lab_check, "time", clock)
    monkeypatch.setattr(lab_check, "api", lambda base, token, path, **kw: _kernels_at(clock.t))
    lab_check.wait_kernel_settled(_LAB, settle=1.0)
    assert 4.0 <= clock.t <= 4.0 + 0.2 + 1e-9
    clock.t = 0.0
    monkeypatch.setattr(lab_check, "api", lambda *a, **kw: [{"id": "k", "execution_state": "busy"}])
    with pytest.raises(RuntimeError, match="did not settle idle within 5 s"):
        lab_check.wait_kernel_settled(_LAB, settle=1.0, timeout=5.0)


def test_repeat_run_tallies_single_tries_and_fails_if_any_failed(monkeypatch, capsys, tmp_path):
    """--repeat-run N: N run checks, each with one try (no second chance to hide a race)."""
    results, seen = iter([True, False, True]), []

    def fake_check(chromium, out, notebook, tries=lab_check.RUN_TRIES):
        seen.append(tries)
        return next(results)

    monkeypatch.setattr(lab_check, "run_check", fake_check)
    assert lab_check.main(["--repeat-run", "3", "--out", str(tmp_path), "--chromium", "/bin/true"]) == 1
    assert seen == [1, 1, 1]
    assert "3 time(s), one try each: 2 passed, 1 failed" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="at least 1"):
        lab_check.main(["--repeat-run", "-2", "--out", str(tmp_path), "--chromium", "/bin/true"])
