"""Helpers to write the workbook's notebooks from plain Python lists of cells (no outputs).

Used by the ``tools/make_nb*.py`` scripts; the notebooks themselves are the artifacts that
``make reproduce`` executes in place.
"""
import nbformat as nbf

KERNEL = {"display_name": "garnet (.venv)", "language": "python", "name": "garnet"}


def build(path, cells):
    """``cells``: list of ("md" | "code" | "params", source) -> write an .ipynb at ``path``."""
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata["language_info"] = {"name": "python"}
    for kind, src in cells:
        src = src.strip("\n")
        if kind == "md":
            nb.cells.append(nbf.v4.new_markdown_cell(src))
        else:
            c = nbf.v4.new_code_cell(src)
            if kind == "params":
                c.metadata["tags"] = ["parameters"]
            nb.cells.append(c)
    nbf.write(nb, path)
