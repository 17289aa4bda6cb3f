"""Progress bars that read well live and once saved: one text line in a notebook, tqdm in a terminal.

``tqdm.auto`` draws an ipywidgets bar in a Jupyter kernel. A saved notebook keeps the widget's
model id but not its state, so the file shows ``0%| | 0/480`` forever (or "Error displaying
widget"). :func:`progress_bar` draws instead:

- in a Jupyter kernel (JupyterLab, papermill, nbval): a plain text line in a display that is
  updated in place (``display(..., display_id=True)`` then ``update``). While the cell runs it
  moves like any bar; the saved notebook holds the last state, e.g.
  ``train grnn/single: 100%|██████████| 750/750 [04:38<00:00, 2.69it/s, loss=0.0734]``;
- elsewhere (the training CLI, benchmarks, a terminal): an ordinary ``tqdm`` bar on stderr.

The arguments are tqdm's (``total``, ``desc``, ``disable``, ``initial``, ``leave``, ...).
"""
from __future__ import annotations

import io

from tqdm.std import tqdm as _tqdm


def in_notebook() -> bool:
    """True inside a Jupyter kernel (IPython's ``ZMQInteractiveShell``)."""
    try:
        from IPython import get_ipython
    except ImportError:  # pragma: no cover - IPython ships with the workbook
        return False
    shell = get_ipython()
    return shell is not None and type(shell).__name__ == "ZMQInteractiveShell"


class NotebookTextBar(_tqdm):
    """A tqdm whose line is shown as ``text/plain`` in one notebook display, updated in place."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("file", io.StringIO())  # tqdm's own writes go nowhere
        kwargs.setdefault("mininterval", 0.5)
        kwargs.setdefault("ascii", False)
        kwargs.setdefault("ncols", 100)
        self._handle = None
        super().__init__(*args, **kwargs)

    def display(self, msg=None, pos=None):  # called by tqdm on every refresh
        if self.disable:
            return
        from IPython.display import display

        if msg == "":  # tqdm erasing a bar with leave=False: keep its last line in the notebook
            return True
        line = msg if msg is not None else self.__str__()
        obj = {"text/plain": line}
        if self._handle is None:
            self._handle = display(obj, raw=True, display_id=True)
        else:
            self._handle.update(obj, raw=True)
        return True

    def close(self):
        if self.disable:
            return
        if not getattr(self, "_closed_once", False):
            self._closed_once = True
            self.refresh()  # the final line (100%, count, elapsed) stays in the saved notebook
        super().close()

    def clear(self, *args, **kwargs):  # nothing to erase: the display is overwritten in place
        pass


def progress_bar(iterable=None, **kwargs):
    """A progress bar (see the module docstring); use like ``tqdm``: ``for x in progress_bar(xs, desc=...)``
    or ``bar = progress_bar(total=n, desc=...)`` ... ``bar.update(1)`` ... ``bar.close()``."""
    cls = NotebookTextBar if in_notebook() else _tqdm
    return cls(iterable, **kwargs)
