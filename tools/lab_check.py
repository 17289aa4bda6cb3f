"""Open the workbook's notebooks in a real JupyterLab in headless Chromium and judge what a reader sees.

``make lab-check`` runs this. It starts one throw-away JupyterLab server (127.0.0.1, random token,
free port, every file it would write redirected to a temporary folder) and loads each notebook's
``/lab/tree/<notebook>`` in headless Chromium, which writes a screenshot and the rendered DOM
(``build/lab-check/<notebook>.png`` and ``.html``). A page fails when

- the notebook did not render (no notebook panel / no cells: a blank page, a login page),
- it shows no figure (no ``<img>`` inside a ``jp-OutputArea`` / ``jp-RenderedImage`` element),
- it shows a widget error ("Error displaying widget", "Loading widget...", "model not found", or a
  tqdm bar frozen as text: the dead progress-bar widgets of an executed notebook),
- it shows a dialog (``.jp-Dialog``: "Build Recommended", "Select Kernel", ...) or a notification
  toast (the "official Jupyter news" prompt).

How the page is read: one ``chromium --headless --screenshot=... --dump-dom URL`` call per notebook
(Debian's Chromium 156 does both from the same page load) with ``--virtual-time-budget=25000``:
virtual time does not advance while fetches are pending, so the DOM is taken after JupyterLab has
loaded, opened the notebook and shown its start-up dialogs (the "Build Recommended" dialog and the
news toast were caught in every run before ``make lab-config``); about 8-13 s of wall time a
notebook on 2 busy cores, and a page caught before the notebook was drawn is loaded once more. The
server gets a fresh trust database, so the notebooks open untrusted as for a first-time reader: a
widget output then shows its text/plain fallback (a frozen "0%|   | 0/24" tqdm bar), which counts
as a widget error like "Loading widget..." does in a trusted notebook.

Then a reader's run (:func:`run_check`): notebook 02 (cheap under the smoke profile), copied with
its jupytext pair into a throw-away folder, is opened in a second throw-away JupyterLab and run the
way a reader runs it, in headless Chromium driven by Playwright (PyPI ``playwright``, launched with
``executable_path=/usr/bin/chromium``: no browser download): once the kernel has stayed idle for
:data:`SETTLE_S`, Kernel > "Restart Kernel and Run All Cells...", the dialog accepted, Ctrl+S. The
saved file must have every code cell executed, a figure and no error output, and the ``.py`` that
JupyterLab's jupytext saved beside it must hold the same cells (:func:`judge_saved`). ``--no-run``
skips it. Measured on a 2-core AMD EPYC (AVX2): 19-26 s for the run (the kernel's start, the settle
time and a real restart included; 8.7-9.4 s before the settle time, when the restart mostly did not
happen), 8-13 s a notebook for the pages. The pages stay on ``--dump-dom``: a Playwright version
could wait on the page instead of a virtual-time budget and share one browser, for at most about
half of the check's time, which does not pay for replacing a check that works and is tested offline
on DOM fixtures.

Before that the server's REST API must list the notebooks and offer the ``garnet`` kernel. The
check itself must leave nothing in the working tree (checkpoints, ``.virtual_documents``, workspace
files, a re-saved notebook): it compares the tree before and after. Exit status 0 when every
notebook passes, 1 when one fails, 2 when the check could not run.

Usage::

    .venv/bin/python tools/lab_check.py                       # notebooks/[0-9][0-9]_*.ipynb
    .venv/bin/python tools/lab_check.py --notebooks build/fixture/*.ipynb [--root DIR]
"""
from __future__ import annotations

import argparse
import hashlib
import html.parser
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from glob import escape as glob_escape
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
KERNEL = "garnet"
WIDGET_ERRORS = ("error displaying widget", "loading widget...", "model not found")
# A tqdm bar as text/plain that never reached its end: the fallback JupyterLab shows for a widget
# output of an untrusted notebook (widget-view is not a "safe" mime type), frozen at its first state,
# e.g. "evaluate:   0%|          | 0/60 [00:00<?, ?it/s]". The workbook's own bars
# (garnet_lib.progress) are text lines updated in place whose saved state is the final one,
# "n/n [elapsed]": a bar at its end is what a reader should see, not a dead widget.
FROZEN_BAR = re.compile(r"\d+%\|.*\|\s*(\d+(?:\.\d+)?)([kMG]?)/(\d+(?:\.\d+)?)([kMG]?)\s*\[")


def is_frozen_bar(text: str) -> bool:
    """True for a text progress bar whose count stopped short of its total (``k/n`` with ``k < n``)."""
    scale = {"": 1, "k": 1e3, "M": 1e6, "G": 1e9}
    for m in FROZEN_BAR.finditer(text):
        done, total = float(m.group(1)) * scale[m.group(2)], float(m.group(3)) * scale[m.group(4)]
        if done < total:
            return True
    return False
# Names the check must never leave behind in the served tree.
ARTIFACTS = (".ipynb_checkpoints", ".virtual_documents", ".jupyter", ".jupyterlab-workspace", "Untitled")
PRUNE = {".git", ".venv", "node_modules", ".cache", "__pycache__"}
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "param", "source",
        "track", "wbr"}


# --------------------------------------------------------------------------- judging a page
@dataclass
class Verdict:
    rendered: bool = False         # a notebook panel with cells is on the page
    cells: int = 0
    figures: int = 0               # <img> inside an output area
    dialogs: list = field(default_factory=list)        # .jp-Dialog titles, toast texts
    widget_errors: list = field(default_factory=list)
    tabs: list = field(default_factory=list)           # labels of the main area's tabs
    dirty: list = field(default_factory=list)          # tabs marked unsaved right after opening
    login_page: bool = False
    problems: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


class _PageParser(html.parser.HTMLParser):
    """One pass over the serialized DOM; keeps the classes of the open elements on a stack."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.v = Verdict()
        self.stack = []       # (tag, frozenset(classes))
        self.capture = []     # [kind, depth, [text parts]] for dialogs / toasts / tab labels
        self.texts = []       # visible text nodes, for the widget-error search

    def _inside(self, pred) -> bool:
        return any(pred(classes) for _, classes in self.stack)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        classes = frozenset((a.get("class") or "").split())
        if tag == "img" and self._inside(lambda c: "jp-RenderedImage" in c
                                         or any(x.startswith("jp-OutputArea") for x in c)):
            self.v.figures += 1
        if tag == "input" and (a.get("type") or "").lower() == "password":
            self.v.login_page = True
        if "jp-NotebookPanel" in classes:
            self.v.rendered = True
        if "jp-Cell" in classes:
            self.v.cells += 1
        if tag in VOID:
            return
        self.stack.append((tag, classes))
        depth = len(self.stack)
        if "jp-Dialog" in classes:
            self.capture.append(["dialog", depth, []])
        elif "Toastify__toast" in classes:
            self.capture.append(["toast", depth, []])
        elif "lm-TabBar-tab" in classes and "jp-mod-dirty" in classes:
            self.capture.append(["dirty", depth, []])
        elif "lm-TabBar-tabLabel" in classes:
            self.capture.append(["tab", depth, []])
        elif a.get("data-mime-type") == "text/plain" and self._inside(
                lambda c: any(x.startswith("jp-OutputArea") for x in c)):
            self.capture.append(["plain", depth, []])

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        # pop up to the matching element (tolerates unclosed children)
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i][0] == tag:
                del self.stack[i:]
                break
        self._flush(len(self.stack))

    def _flush(self, depth: int):
        """Close the captures of elements deeper than ``depth``."""
        while self.capture and self.capture[-1][1] > depth:
            kind, _, parts = self.capture.pop()
            text = " ".join(" ".join(parts).split())
            if kind == "tab":
                if text:
                    self.v.tabs.append(text)
            elif kind == "dirty":
                self.v.dirty.append(text or "(unnamed tab)")
            elif kind == "plain":
                if is_frozen_bar(text):
                    self.v.widget_errors.append(f"progress bar shown as text (dead widget): {text[:80]}")
            else:
                self.v.dialogs.append(f"{kind}: {text[:120] or '(no text)'}")

    def handle_data(self, data):
        if self.stack and self.stack[-1][0] in ("script", "style", "template"):
            return
        if data.strip():
            self.texts.append(data.strip())
            for c in self.capture:
                c[2].append(data)


def judge_page(dom: str, notebook: str | None = None, need_figure: bool = True) -> Verdict:
    """Judge a JupyterLab page from its serialized DOM (``chromium --dump-dom``).

    ``notebook``: the file name that must be open in a tab; ``need_figure``: fail without a figure.
    """
    p = _PageParser()
    p.feed(dom)
    p.close()
    p._flush(0)   # elements left open by a truncated DOM
    v = p.v
    for t in p.texts:
        low = t.lower()
        if any(w in low for w in WIDGET_ERRORS):
            v.widget_errors.append(" ".join(t.split())[:120])
        elif "official jupyter news" in low and not any("news" in d.lower() for d in v.dialogs):
            v.dialogs.append(f"text: {t[:120]}")
    if not v.rendered or v.cells == 0:
        v.problems.append("notebook not rendered" + (" (login page: token refused?)" if v.login_page else ""))
    elif notebook and not any(notebook in t for t in v.tabs):
        v.problems.append(f"no tab for {notebook} (tabs: {v.tabs})")
    if need_figure and v.figures == 0:
        v.problems.append("no figure")
    if v.widget_errors:
        v.problems.append(f"{len(v.widget_errors)} widget error(s)")
    if v.dialogs:
        v.problems.append(f"{len(v.dialogs)} dialog(s)/prompt(s)")
    return v


# --------------------------------------------------------------------------- processes
class Interrupted(Exception):
    pass


def _on_sigterm(signum, frame):
    raise Interrupted(f"signal {signum}")


def stop(proc: subprocess.Popen | None, name: str, grace: float = 10.0):
    """Terminate a process started with start_new_session=True (its whole group), then kill it."""
    if proc is None or proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            print(f"  {name} did not stop on {sig.name}", file=sys.stderr)


def run_group(cmd, timeout, **kw) -> subprocess.CompletedProcess:
    """subprocess.run that kills the whole process group on a timeout or Ctrl-C (chromium forks)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, **kw)
    try:
        out, err = proc.communicate(timeout=timeout)
    except BaseException:
        stop(proc, cmd[0], grace=2.0)
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def ensure_chromium(path: str) -> str:
    if os.path.exists(path):
        return path
    if path != CHROMIUM:
        sys.exit(f"lab-check: no chromium at {path}")
    sudo = [] if os.geteuid() == 0 else ["sudo"]
    cmd = " ".join(sudo + ["apt-get", "update", "-qq"]) + " && " + " ".join(
        sudo + ["apt-get", "install", "-y", "-qq", "chromium"])
    print(f"lab-check: {CHROMIUM} missing, installing Debian's chromium: {cmd}", flush=True)
    subprocess.run(cmd, shell=True, check=True)
    if not os.path.exists(CHROMIUM):
        sys.exit("lab-check: chromium still missing after apt-get install")
    return CHROMIUM


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def api(base: str, token: str, path: str, timeout: float = 10.0):
    req = urllib.request.Request(f"{base}{path}", headers={"Authorization": f"token {token}"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.load(r)


class Lab:
    """A JupyterLab server that writes nothing outside ``tmp``; ``env``: extra environment of the
    server and so of its kernels (e.g. ``GARNET_PROFILE``; a value None unsets the variable)."""

    def __init__(self, root: Path, tmp: Path, env: dict | None = None):
        self.root, self.tmp = root, tmp
        self.env = dict(env or {})
        self.token = secrets.token_hex(24)
        self.proc = None
        self.port = None
        self.log_path = tmp / "jupyter-lab.log"
        self.user_settings = tmp / "user-settings"
        (tmp / "notary").mkdir()
        # the check saves nothing: no autosave of an opened notebook
        d = self.user_settings / "@jupyterlab" / "docmanager-extension"
        d.mkdir(parents=True)
        (d / "plugin.jupyterlab-settings").write_text('{"autosave": false}\n')

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, tries: int = 5, timeout: float = 120.0):
        env = dict(os.environ, JUPYTER_RUNTIME_DIR=str(self.tmp / "runtime"),
                   JP_LSP_VIRTUAL_DIR=str(self.tmp / "virtual_documents"), **self.env)
        env = {k: v for k, v in env.items() if v is not None}   # env value None: unset it
        for attempt in range(tries):
            self.port = free_port()
            cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", "--allow-root", "--ip=127.0.0.1",
                   f"--port={self.port}", "--ServerApp.port_retries=0",
                   f"--IdentityProvider.token={self.token}",
                   f"--ServerApp.root_dir={self.root}",
                   f"--FileCheckpoints.checkpoint_dir={self.tmp / 'checkpoints'}",
                   f"--LabApp.user_settings_dir={self.user_settings}",
                   f"--LabApp.workspaces_dir={self.tmp / 'workspaces'}",
                   # a fresh trust database: the notebooks open untrusted, as for a first-time reader
                   f"--NotebookNotary.data_dir={self.tmp / 'notary'}",
                   f"--LanguageServerManager.virtual_documents_dir={self.tmp / 'virtual_documents'}"]
            with open(self.log_path, "ab") as log:
                self.proc = subprocess.Popen(cmd, cwd=self.tmp, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                             stderr=subprocess.STDOUT, start_new_session=True)
            t0 = time.time()
            while time.time() - t0 < timeout:
                if self.proc.poll() is not None:
                    break
                try:
                    api(self.base, self.token, "/api/status", timeout=2)
                    return
                except (urllib.error.URLError, ConnectionError, OSError, ValueError):
                    time.sleep(0.3)
            else:
                raise RuntimeError(f"JupyterLab did not answer within {timeout:.0f} s\n{self.log_tail()}")
            log = self.log_tail()
            if "already in use" in log or "Address already in use" in log:
                print(f"lab-check: port {self.port} taken, trying another", flush=True)
                continue
            raise RuntimeError(f"JupyterLab exited with {self.proc.returncode}\n{log}")
        raise RuntimeError(f"no free port after {tries} tries")

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self):
        stop(self.proc, "jupyter lab")


def open_in_chromium(chromium: str, url: str, png: Path, tmp: Path, budget_ms: int):
    """Load ``url`` once: screenshot to ``png`` and return the DOM (both from the same page load)."""
    profile = Path(tempfile.mkdtemp(prefix="chromium-", dir=tmp))
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1400,9000",
           f"--virtual-time-budget={budget_ms}", f"--user-data-dir={profile}", "--no-first-run",
           "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars", "--mute-audio",
           "--disable-dev-shm-usage", f"--screenshot={png}", "--dump-dom", url]
    try:
        r = run_group(cmd, timeout=180)
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    if r.returncode != 0 or not r.stdout.strip():
        raise RuntimeError(f"chromium exited {r.returncode}: {r.stderr.decode(errors='replace')[-2000:]}")
    return r.stdout.decode("utf-8", errors="replace")


# --------------------------------------------------------------------------- running a notebook
#: The notebook the run check executes in JupyterLab (cheap under the smoke profile: it renders its own scene).
RUN_NOTEBOOK = "notebooks/02_unprojection_walkthrough.ipynb"
RUN_ALL = "Restart Kernel and Run All Cells"
#: Seconds the kernel must read idle before the restart is chosen (:func:`wait_kernel_settled`).
SETTLE_S = 2.0
#: The open notebook's toolbar indicator once its kernel is connected and idle (JupyterLab 4).
IDLE_INDICATOR = '.jp-NotebookPanel:not(.lm-mod-hidden) .jp-Notebook-ExecutionIndicator[data-status="idle"]'
#: Seconds with cells queued on the page and the kernel idle after which the run counts as lost.
STALL_S = 30.0
#: Tries of the run check, each in a fresh JupyterLab and browser: a lost kernel connection (a race
#: in the server, not in the notebook) is tried again once, and said so; any other failure is final.
RUN_TRIES = 2
#: JavaScript: the input prompts of the open notebook's code cells ("[3]:", "[*]:", "[ ]:").
_PROMPTS_JS = """() => [...document.querySelectorAll('.jp-NotebookPanel:not(.lm-mod-hidden) .jp-CodeCell .jp-InputPrompt')]
    .map(e => e.textContent.trim())"""


def judge_saved(nb: dict, py_text: str | None) -> tuple[dict, list]:
    """Judge a notebook saved by JupyterLab after "Restart Kernel and Run All Cells": ``nb`` the
    saved ``.ipynb`` (its JSON), ``py_text`` its jupytext pair as saved beside it (None: missing).

    Returns ``(stats, problems)``: stats ``{"code_cells", "executed", "figures", "errors"}``
    (figures: outputs with an ``image/png``); a problem for a code cell left unexecuted, for an
    error output, for no figure, and for a pair whose cells differ from the notebook's
    (type and source of each cell, read back with jupytext)."""
    import jupytext

    cells = nb.get("cells", [])
    code = [c for c in cells if c.get("cell_type") == "code"]
    outputs = [o for c in code for o in c.get("outputs", [])]
    stats = {"code_cells": len(code), "executed": sum(c.get("execution_count") is not None for c in code),
             "figures": sum("image/png" in o.get("data", {}) for o in outputs),
             "errors": sum(o.get("output_type") == "error" for o in outputs)}
    problems = []
    if not code:
        problems.append("no code cells")
    elif stats["executed"] < len(code):
        problems.append(f"{len(code) - stats['executed']} of {len(code)} code cells not executed")
    if stats["errors"]:
        first = next(o for o in outputs if o.get("output_type") == "error")
        problems.append(f"{stats['errors']} error output(s), first: {first.get('ename')}: "
                        f"{str(first.get('evalue'))[:120]}")
    if not stats["figures"]:
        problems.append("no figure saved")
    if py_text is None:
        problems.append("the jupytext pair (.py) is missing after the save")
    else:
        def key(cs):
            return [(c["cell_type"], "".join(c["source"]).strip()) for c in cs]
        paired = jupytext.reads(py_text, fmt="py:percent")
        a, b = key(cells), key(paired.cells)
        if a != b:
            i = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            problems.append(f"the saved .py is out of sync with the .ipynb ({len(b)} against {len(a)} cells, "
                            f"first difference at cell {i})")
    return stats, problems


def _any_busy(kernels: list[dict]) -> bool:
    """Whether any kernel of a REST ``/api/kernels`` answer is not idle."""
    return any(k.get("execution_state") != "idle" for k in kernels)


def kernel_busy(lab: "Lab") -> bool:
    """Whether any kernel of the server is busy (REST ``/api/kernels``)."""
    return _any_busy(api(lab.base, lab.token, "/api/kernels"))


def wait_kernel_settled(lab: "Lab", settle: float = SETTLE_S, timeout: float = 120.0) -> None:
    """Wait until every kernel of the server has read idle (REST) for ``settle`` seconds on end
    (:data:`SETTLE_S`), as a reader's pause before the first menu is; RuntimeError after ``timeout``."""
    t0, since = time.time(), None
    while True:
        kernels = api(lab.base, lab.token, "/api/kernels")
        idle = bool(kernels) and not _any_busy(kernels)
        since = (since or time.time()) if idle else None
        if since and time.time() - since >= settle:
            return
        if time.time() - t0 > timeout:
            raise RuntimeError(f"the kernel did not settle idle within {timeout:.0f} s ({kernels})")
        time.sleep(0.2)


def run_in_lab(chromium: str, lab: "Lab", rel: str, png: Path, timeout: float = 600.0) -> dict:
    """Do what a reader does in JupyterLab, in headless Chromium driven by Playwright: open ``rel``
    (a path under ``lab.root``), wait until its kernel is idle (:func:`wait_kernel_settled`), choose
    Kernel > "Restart Kernel and Run All Cells...", accept the
    dialog, wait until every code cell has run (or the kernel is idle with nothing left queued: an
    error stops the run), save with Ctrl+S and wait until the file is written. Returns
    ``{"seconds", "prompts"}``; raises RuntimeError with what was missing on the page."""
    from playwright.sync_api import Error as PlaywrightError, sync_playwright

    path = lab.root / rel
    before = path.stat().st_mtime_ns
    url = f"{lab.base}/lab/tree/{urllib.parse.quote(rel)}?token={lab.token}&reset"
    t0 = time.time()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, headless=True,
                                     args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.set_default_timeout(120_000)
            page.goto(url, wait_until="domcontentloaded")
            page.wait_for_selector(".jp-NotebookPanel .jp-CodeCell .jp-InputPrompt")
            # as a reader does, wait until the kernel is Idle (toolbar) and has stayed so (REST) before
            # restarting it. Chosen at once (0.3 s after the kernel started, the page's first kernel
            # websocket still opening), the restart mostly did not happen, and its reconnect could race:
            # jupyter_server replaced the "stale" connection, misread a message of the closed one
            # (struct.error in deserialize_binary_message) and the queued cells never reached the kernel.
            # AVX2, 2 cores, `lab_check.py --repeat-run`: lost 1 of 12 at once, 2 of 13 after the indicator
            # only, 0 of 28 after SETTLE_S (no stale connection; the kernel restarted in each of the 20 logged)
            page.wait_for_selector(IDLE_INDICATOR)
            wait_kernel_settled(lab)
            page.locator(".lm-MenuBar-item", has_text="Kernel").first.click()
            page.locator(".lm-Menu-item:visible", has_text=RUN_ALL).first.click()
            page.locator(".jp-Dialog .jp-mod-accept").click()   # "Restart Kernel?": the accept button
            page.wait_for_selector(".jp-Dialog", state="detached")
            started, idle_since, stalled_since, prompts, seen = time.time(), None, None, [], False
            while True:
                prompts = page.evaluate(_PROMPTS_JS)
                numbered = bool(prompts) and all(re.fullmatch(r"\[\d+\]:", p) for p in prompts)
                queued = any(p == "[*]:" for p in prompts)
                busy = kernel_busy(lab)
                # cells queued on the page while the kernel sits idle: the page's requests never reached it
                # (seen once: jupyter_server misread the reconnected kernel websocket's first binary message,
                # "struct.error: unpack requires a buffer", after "Replacing stale connection")
                stalled_since = (stalled_since or time.time()) if queued and not busy else None
                if stalled_since and time.time() - stalled_since > STALL_S:
                    raise RuntimeError(f"cells queued but the kernel idle for {STALL_S:.0f} s: the page's "
                                       f"connection to the kernel was lost (prompts {prompts})")
                # seen: the run has started. Until then the prompts still show the committed run's numbers
                # and the restarting kernel may read idle: a save then caught 6 of 9 cells run
                seen = seen or busy or queued
                if numbered and not busy and seen:
                    break
                idle_since = None if (busy or queued) else (idle_since or time.time())
                if idle_since and time.time() - idle_since > 5 and time.time() - started > 10:
                    break   # nothing runs and nothing is queued: the run stopped (an error)
                if time.time() - t0 > timeout:
                    raise RuntimeError(f"the run did not finish within {timeout:.0f} s (prompts {prompts})")
                time.sleep(0.5)
            page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .jp-Notebook").first.click(position={"x": 5, "y": 5})
            page.keyboard.press("Control+s")
            deadline, pressed = time.time() + 60, time.time()
            while path.stat().st_mtime_ns == before or page.locator(".lm-TabBar-tab.jp-mod-current.jp-mod-dirty").count():
                if time.time() > deadline:
                    raise RuntimeError("Ctrl+S did not save the notebook within 60 s")
                if path.stat().st_mtime_ns != before and time.time() - pressed > 3:
                    # saved, and dirty again: an output the server had buffered came after the save
                    # (seen once in JupyterLab's log, "Replaying 1 buffered messages"); save again, as a reader would
                    page.keyboard.press("Control+s")
                    pressed = time.time()
                time.sleep(0.3)
            page.screenshot(path=str(png), full_page=True)
        except PlaywrightError as e:
            raise RuntimeError(f"in JupyterLab: {str(e).splitlines()[0]}") from e
        finally:
            browser.close()
    return {"seconds": time.time() - t0, "prompts": prompts}


def run_check(chromium: str, out: Path, notebook: str = RUN_NOTEBOOK, tries: int = RUN_TRIES) -> bool:
    """Run ``notebook`` (a copy, with its jupytext pair, in a throw-away folder) in JupyterLab under
    the smoke profile (:func:`run_in_lab`) and judge what was saved (:func:`judge_saved`). Its
    figures and run costs go to the throw-away folder too; the working tree is untouched. A run whose
    kernel connection was lost (:data:`STALL_S`) is tried again (up to ``tries``, :data:`RUN_TRIES`) in a
    fresh JupyterLab, on a fresh copy, and the printed line says so; any other failure fails the check."""
    src = REPO / notebook
    tmp = Path(tempfile.mkdtemp(prefix="garnet-lab-run-"))
    root = tmp / "root"
    rel = Path(notebook)
    (root / rel.parent).mkdir(parents=True)
    env = {"GARNET_PROFILE": "smoke", "GARNET_FIGURES": str(tmp / "figures"),
           "MPLBACKEND": None}   # None: unset, the kernel's own inline backend, as for a reader
    retried = ""
    try:
        for attempt in range(1, tries + 1):
            for f in (src, src.with_suffix(".py")):  # a fresh copy each try
                shutil.copy2(f, root / rel.parent / f.name)
            shutil.rmtree(tmp / "lab", ignore_errors=True)
            (tmp / "lab").mkdir()
            lab = Lab(root, tmp / "lab", env=env)
            try:
                lab.start()
                res = run_in_lab(chromium, lab, rel.as_posix(), out / f"run-{src.stem}.png")
                break
            except RuntimeError as e:
                lost = "connection to the kernel was lost" in str(e)
                if not lost or attempt == tries:
                    print(f"FAIL run {notebook}: {e}\n{lab.log_tail(10)}", flush=True)
                    return False
                retried = f"; tried again after: {e}"
                print(f"lab-check: run {notebook}, try {attempt} of {tries}: {e}; trying again in a fresh "
                      f"JupyterLab\n{lab.log_tail(10)}", flush=True)
            finally:
                lab.stop()
        saved = root / rel
        py = saved.with_suffix(".py")
        stats, problems = judge_saved(json.loads(saved.read_text()), py.read_text() if py.exists() else None)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    status = "ok  " if not problems else "FAIL"
    print(f"{status} run {notebook} (smoke, {RUN_ALL}, saved): {stats['executed']} of {stats['code_cells']} "
          f"code cells executed, {stats['figures']} figures, {stats['errors']} errors, pair in sync: "
          f"{not any('pair' in p or 'sync' in p for p in problems)} ({res['seconds']:.1f} s{retried})"
          + ("" if not problems else f" -> {'; '.join(problems)}"), flush=True)
    return not problems


# --------------------------------------------------------------------------- the working tree
def tree_state(root: Path, notebooks) -> dict:
    """What the check could leave behind: git status, Jupyter artifacts under root, notebook hashes."""
    state = {"git": set(), "artifacts": set(), "hashes": {}}
    if (REPO / ".git").exists() and shutil.which("git"):
        r = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=all"],
                           capture_output=True, text=True)
        state["git"] = {l for l in r.stdout.splitlines() if l.strip()}
    out_dir = (REPO / "build" / "lab-check").resolve()
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames[:] = [n for n in dirnames if n not in PRUNE and (d / n).resolve() != out_dir]
        for n in dirnames + filenames:
            if any(a in n for a in ARTIFACTS):
                state["artifacts"].add(str((d / n).relative_to(root)))
    for nb in notebooks:   # the notebook and its jupytext pair (01_x.py beside 01_x.ipynb)
        for f in sorted(nb.parent.glob(glob_escape(nb.stem) + ".*")):
            if f.is_file():
                state["hashes"][str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return state


def tree_changes(before: dict, after: dict):
    """-> (failures, warnings): what the check left vs. other changes made meanwhile."""
    fails, warns = [], []
    for a in sorted(after["artifacts"] - before["artifacts"]):
        fails.append(f"left {a}")
    for nb, h in after["hashes"].items():
        if before["hashes"].get(nb) != h:
            fails.append(f"modified {nb}")
    for line in sorted(after["git"] - before["git"]):
        if any(a in line for a in ARTIFACTS):
            fails.append(f"git status: {line}")
        else:   # another engineer's edit during the check, most likely
            warns.append(f"git status changed meanwhile: {line}")
    return fails, warns


# --------------------------------------------------------------------------- main
def repeat_run(chromium: str, out: Path, notebook: str, n: int) -> int:
    """Run :func:`run_check` ``n`` times with one try each and print how many passed: the measure
    behind :data:`SETTLE_S` (a flaky race shows only over many tries). Returns 1 if any failed."""
    from tqdm import tqdm

    if n < 1:
        raise SystemExit(f"lab-check: --repeat-run wants a count of at least 1, got {n}")
    out.mkdir(parents=True, exist_ok=True)
    passed = 0
    for _ in tqdm(range(n), desc=f"run {Path(notebook).name}", unit="try"):
        passed += run_check(chromium, out, notebook, tries=1)
    print(f"lab-check: run {notebook} {n} time(s), one try each: {passed} passed, {n - passed} failed", flush=True)
    return 0 if passed == n else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--notebooks", nargs="+", type=Path,
                    help="notebooks to open (default: notebooks/[0-9][0-9]_*.ipynb)")
    ap.add_argument("--root", type=Path, default=REPO, help="JupyterLab's root_dir (default: the repo)")
    ap.add_argument("--out", type=Path, default=REPO / "build" / "lab-check", help="screenshots and DOM dumps")
    ap.add_argument("--budget", type=int, default=25000, help="chromium --virtual-time-budget in ms")
    ap.add_argument("--chromium", default=CHROMIUM)
    ap.add_argument("--run", default=RUN_NOTEBOOK, metavar="NOTEBOOK",
                    help=f"a notebook (repo-relative) to run in JupyterLab and save, in a copy (default {RUN_NOTEBOOK})")
    ap.add_argument("--no-run", action="store_true", help="only open the notebooks; run none")
    ap.add_argument("--repeat-run", type=int, default=0, metavar="N",
                    help="only the run check, N times with no second try, and a tally (how often a run is lost)")
    args = ap.parse_args(argv)
    if args.repeat_run:
        return repeat_run(ensure_chromium(args.chromium), args.out, args.run, args.repeat_run)

    t_start = time.time()
    root = args.root.resolve()
    notebooks = [p.resolve() for p in (args.notebooks or sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb")))]
    if not notebooks:
        print("lab-check: no notebooks to check", file=sys.stderr)
        return 2
    for nb in notebooks:
        if not nb.is_file() or not nb.is_relative_to(root):
            print(f"lab-check: {nb} is not a file under --root {root}", file=sys.stderr)
            return 2
    chromium = ensure_chromium(args.chromium)
    args.out.mkdir(parents=True, exist_ok=True)

    signal.signal(signal.SIGTERM, _on_sigterm)
    before = tree_state(root, notebooks)
    tmp = Path(tempfile.mkdtemp(prefix="garnet-lab-check-"))
    lab = Lab(root, tmp)
    failed = []
    try:
        lab.start()
        print(f"lab-check: JupyterLab on 127.0.0.1:{lab.port} (root {root}), up after "
              f"{time.time() - t_start:.1f} s", flush=True)

        specs = api(lab.base, lab.token, "/api/kernelspecs")["kernelspecs"]
        if KERNEL not in specs:
            print(f"FAIL kernelspecs: no '{KERNEL}' kernel offered (have {sorted(specs)})")
            failed.append("kernelspec")
        listed = {}
        for parent in sorted({nb.parent for nb in notebooks}):
            rel = parent.relative_to(root).as_posix()
            rel = "" if rel == "." else rel
            items = api(lab.base, lab.token, "/api/contents/" + urllib.parse.quote(rel) + "?content=1")["content"]
            names = {i["name"] for i in items if i["type"] == "notebook"}
            print(f"lab-check: /api/contents/{rel} lists {len(names)} notebook(s)")
            if not names:
                failed.append(f"no notebooks in {rel or root}")
            listed[parent] = names

        for nb in notebooks:
            rel = nb.relative_to(root).as_posix()
            png = args.out / f"{nb.stem}.png"
            if nb.name not in listed[nb.parent]:
                print(f"FAIL {rel}: not listed by the contents API")
                failed.append(rel)
                continue
            url = f"{lab.base}/lab/tree/{urllib.parse.quote(rel)}?token={lab.token}&reset"
            t0 = time.time()
            for attempt in range(2):   # one retry for a page caught before JupyterLab drew it
                dom = open_in_chromium(chromium, url, png, tmp, args.budget)
                v = judge_page(dom, notebook=nb.name)
                if v.rendered and v.cells:
                    break
                print(f"lab-check: {rel} not rendered yet, loading it again", flush=True)
            (args.out / f"{nb.stem}.html").write_text(dom)
            status = "ok  " if v.ok else "FAIL"
            print(f"{status} {rel}: figures={v.figures} cells={v.cells} dialogs={v.dialogs} "
                  f"widget_errors={v.widget_errors[:3]}{'...' if len(v.widget_errors) > 3 else ''} "
                  f"screenshot={os.path.relpath(png, REPO)} ({time.time() - t0:.1f} s)"
                  + ("" if v.ok else f" -> {'; '.join(v.problems)}"), flush=True)
            if v.dirty:
                print(f"  note: {', '.join(v.dirty)} marked unsaved right after opening "
                      "(JupyterLab's autosave would rewrite it in a `make lab` session)")
            if not v.ok:
                failed.append(rel)
        if not args.no_run and not run_check(chromium, args.out, args.run):
            failed.append(f"run {args.run}")
    except (KeyboardInterrupt, Interrupted) as e:
        print(f"lab-check: interrupted ({str(e) or 'Ctrl-C'})", file=sys.stderr)
        return 130
    except (RuntimeError, urllib.error.URLError, OSError, KeyError, ValueError, subprocess.SubprocessError) as e:
        print(f"lab-check: could not run: {e}", file=sys.stderr)
        return 2
    finally:
        lab.stop()
        shutil.rmtree(tmp, ignore_errors=True)
        fails, warns = tree_changes(before, tree_state(root, notebooks))
        for w in warns:
            print(f"lab-check: note: {w}")
        for f in fails:
            print(f"FAIL working tree: the check {f}")
        failed += fails
    print(f"lab-check: {len(notebooks)} notebook(s), {len(failed)} failure(s), {time.time() - t_start:.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
