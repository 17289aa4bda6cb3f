"""Time one command of the README in a clone, and record what it cost (``figures/command_costs.csv``).

The costs that issue 32 asks for beside the run's own (``make test`` and ``make reproduce
PROFILE=smoke`` from a fresh clone, on the CPU kind used) are not written by any notebook: this
tool runs the command, waits for it, and appends one row (:data:`COLUMNS`) to the CSV named by
``--out``:

- ``command``: the command line as given; ``tree``: ``fresh clone`` when the working tree had
  nothing beyond its commit when the command started (``git status --porcelain --ignored`` printed
  nothing: no ``.venv``, no ``build/``, no local change), else ``used tree``; ``commit``: the
  clone's ``HEAD`` (12 hex digits);
- ``cpu``: :func:`garnet_lib.utils.cpu_kind` as the clone's ``.venv`` reports it after the command
  (the command is what installs it; empty when there is none), ``cpu_model``: ``/proc/cpuinfo``'s
  model name and family;
- ``wall_s``: seconds from start to end (``wall_min``: in minutes, 0.1); ``peak_rss_mb``: the largest
  resident set of any process the command started (``getrusage(RUSAGE_CHILDREN).ru_maxrss``, what
  ``/usr/bin/time -v`` reports; ``peak_rss_gb``: in GB of 1024 MB, 0.1);
  ``rc``: its exit status; ``finished_utc``.

The CSV is rewritten whole through a temporary file renamed onto it, so an interrupted write leaves
the old one. The tool exits with the command's status. Standard library only (it runs before the
clone's ``.venv`` exists). The README's results section lists the rows (``python -m
garnet_lib.readme``).

Run, in the clone: ``python3 /path/to/tools/timed.py --out /path/to/figures/command_costs.csv -- make test``.
"""
from __future__ import annotations

import argparse
import csv
import os
import resource
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

COLUMNS = ["command", "tree", "commit", "cpu", "cpu_model", "wall_s", "wall_min", "peak_rss_mb", "peak_rss_gb", "rc",
           "finished_utc"]


def _git(args: list[str], cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def cpu_model(path="/proc/cpuinfo") -> str:
    """``"<model name> (family <n>)"`` of the first CPU in ``path``; ``""`` where it cannot be read."""
    fields = {}
    try:
        for line in Path(path).read_text().splitlines():
            if not line.strip():
                break
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    except OSError:
        return ""
    name = fields.get("model name", "")
    return f"{name} (family {fields['cpu family']})" if name and "cpu family" in fields else name


def venv_cpu_kind(cwd: Path) -> str:
    """The clone's ``garnet_lib.utils.cpu_kind()``, by its ``.venv``'s python; ``""`` without one."""
    py = cwd / ".venv" / "bin" / "python"
    if not py.exists():
        return ""
    out = subprocess.run([str(py), "-c", "from garnet_lib.utils import cpu_kind; print(cpu_kind())"],
                         cwd=cwd, capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else ""


def append_row(path: Path, row: dict) -> None:
    """Append ``row`` to the CSV ``path`` (header :data:`COLUMNS`), atomically; refuses a file whose
    header is not :data:`COLUMNS`."""
    rows = []
    if path.exists():
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames != COLUMNS:
                raise SystemExit(f"{path}: expected the columns {COLUMNS}, found {reader.fieldnames}")
            rows = list(reader)
    rows.append(row)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def run(command: list[str], out: Path, cwd: Path) -> int:
    """Run ``command`` in ``cwd``, append its row to ``out``, return its exit status."""
    if not command:
        raise SystemExit("no command given: put it after `--`, e.g. `-- make test`")
    out = out.resolve()
    if not out.parent.is_dir():
        raise SystemExit(f"--out {out}: its folder does not exist")
    commit = _git(["rev-parse", "--short=12", "HEAD"], cwd).strip()
    tree = "used tree" if _git(["status", "--porcelain", "--ignored"], cwd).strip() else "fresh clone"
    t0 = time.monotonic()
    rc = subprocess.run(command, cwd=cwd).returncode
    wall = time.monotonic() - t0
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # kilobytes on Linux
    row = {"command": shlex.join(command), "tree": tree, "commit": commit, "cpu": venv_cpu_kind(cwd),
           "cpu_model": cpu_model(), "wall_s": f"{wall:.1f}", "wall_min": f"{wall / 60:.1f}",
           "peak_rss_mb": f"{peak_kb / 1024:.0f}", "peak_rss_gb": f"{peak_kb / 1024 ** 2:.1f}", "rc": rc,
           "finished_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M")}
    append_row(out, row)
    print(f"timed.py: {row['command']} rc={rc} in {wall / 60:.1f} min, peak {row['peak_rss_mb']} MB "
          f"({row['tree']} at {commit}, {row['cpu'] or 'no .venv'}); row appended to {out}", file=sys.stderr)
    return rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tools/timed.py", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the CSV to append the row to (figures/command_costs.csv)")
    ap.add_argument("--cwd", type=Path, default=Path.cwd(), help="the clone to run in (default: here)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    return run(command, args.out, args.cwd.resolve())


if __name__ == "__main__":
    sys.exit(main())
