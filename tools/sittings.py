"""``make reproduce`` over several sittings, and what each notebook's sittings cost in all.

On a slow machine ``make reproduce`` from empty caches outlasts one sitting (a 2-core AVX2 machine:
the README's results section gives `make estimate`'s hours there). Stopped, it loses only the
notebook it was running: that notebook's trainings resume from their last checkpoints next time. But
the notebook's own record in ``figures/run_costs.csv`` then covers its last sitting only (``caches``
reads ``partial``), and the sittings before it are lost to the accounting. This tool keeps them:

- ``run``: the notebooks of ``make reproduce`` (then ``--longer``'s notebook 09), one at a time, with
  the Makefile's own papermill command, in place, then ``jupytext --sync``. A notebook that finished is
  marked in ``<state>/done/`` and skipped next time; one that was cut off is restored from git first
  (a notebook written half-way is not trusted) and executed again. Each start and end goes to
  ``<state>/log.txt``, and a heartbeat file is rewritten every 30 s while it runs: at its next start
  the tool logs the last heartbeat as the moment the previous sitting was cut off. After each
  notebook it also writes the log's ``segments`` to the clone's ``figures/run_segments.csv``, so that
  the notebooks after it (08's cost table, through :func:`garnet_lib.runcost.recorded_runs`) count a
  notebook's sittings as its one run from empty caches.
- ``segments``: that log as a CSV (:data:`SEGMENT_COLUMNS`), one row per sitting of a notebook: its
  start, its end (``ended``: ``finished``, ``failed`` or ``cut off``, with the log's own words for
  how the moment is known) and its wall time (seconds, and minutes to 0.1). Where
  ``figures/run_segments.csv`` exists, ``python -m garnet_lib.estimate --compare`` adds a split
  notebook's sittings up and the README lists them.

The tool needs only the standard library (and ``git``, ``make``): it runs before the clone's
``.venv`` exists, so it writes its CSV itself rather than through ``garnet_lib.tables``.

The log lines (``== <UTC> start <notebook>``, ``== <UTC> end <notebook> rc=<code>``, ``== <UTC> cut
off <how known>``) may also be written by hand, e.g. for a sitting stopped before the heartbeat
existed: the reason in parentheses is kept in the CSV.

Run: ``python tools/sittings.py run --clone DIR --state DIR [--profile cpu] [--longer]`` (``make env``
in the clone first, if its ``.venv`` is not installed; ``GARNET_CACHE`` must point outside the clone) and
``python tools/sittings.py segments <state>/log.txt [--profile cpu] [--out figures/run_segments.csv]``.
"""
from __future__ import annotations

import argparse
import csv
import os
import re
import subprocess
import sys
import threading
from datetime import datetime, timezone
from pathlib import Path

#: The file of the clone's figures folder the sittings are written to (as ``garnet_lib.runcost.SEGMENTS_CSV``
#: names it; the tool runs without the clone's ``.venv``, so it cannot import it).
SEGMENTS_CSV = "run_segments.csv"
#: The columns of ``run_segments.csv``.
SEGMENT_COLUMNS = ["notebook", "profile", "started_utc", "ended_utc", "wall_s", "wall_min", "ended"]
STAMP = "%Y-%m-%d %H:%M:%S"
LINE = re.compile(r"^== (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) (start (\S+)|end (\S+) rc=(-?\d+)|cut off(.*)|all done)\s*$")
HEARTBEAT_S = 30


def _now() -> str:
    return datetime.now(timezone.utc).strftime(STAMP)


def segments(lines, profile: str = "cpu") -> list[dict]:
    """The sittings of each notebook in the log ``lines`` (see the module docstring), in log order.
    Raises ``ValueError`` naming the line for a line that is not of the log's form (lines not
    starting with ``==`` are other output and skipped), an end or a cut-off without a start, or a
    start while another notebook's sitting is open."""
    out, open_ = [], None
    for k, raw in enumerate(lines, 1):
        line = raw.rstrip("\n")
        if not line.startswith("=="):
            continue
        m = LINE.match(line)
        if not m:
            raise ValueError(f"log line {k} is not '== <UTC> start|end|cut off ...': {line!r}")
        when = datetime.strptime(m.group(1), STAMP)
        if m.group(3):
            if open_ is not None:
                raise ValueError(f"log line {k}: {m.group(3)} starts while {open_[0]} (started {open_[1]}) "
                                 "has neither ended nor been cut off")
            open_ = (m.group(3), when)
            continue
        if m.group(2) == "all done":
            continue
        if open_ is None:
            raise ValueError(f"log line {k} ends a sitting that never started: {line!r}")
        nb, start = open_
        if m.group(4):
            if m.group(4) != nb:
                raise ValueError(f"log line {k} ends {m.group(4)}, but the open sitting is {nb}'s")
            ended = "finished" if m.group(5) == "0" else f"failed (rc {m.group(5)})"
        else:
            how = m.group(6).strip()
            how = how[1:-1] if how.startswith("(") and how.endswith(")") else how
            ended = "cut off" + (f": {how}" if how else "")
        if when < start:
            raise ValueError(f"log line {k} ends {nb}'s sitting before it started ({start:%H:%M:%S})")
        out.append({"notebook": nb, "profile": profile, "started_utc": start.strftime(STAMP),
                    "ended_utc": when.strftime(STAMP), "wall_s": round((when - start).total_seconds(), 1),
                    "wall_min": round((when - start).total_seconds() / 60, 1), "ended": ended})
        open_ = None
    return out


def write_segments(rows: list[dict], path: Path) -> None:
    """``rows`` as ``path`` (CSV, :data:`SEGMENT_COLUMNS`), written to a temporary file and renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SEGMENT_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def notebooks(clone: Path, longer: bool) -> list[Path]:
    """``make reproduce``'s notebooks of ``clone`` in order (``09_longer_training`` last, if ``longer``)."""
    nbs = sorted(p for p in (clone / "notebooks").glob("[0-9][0-9]_*.ipynb") if not p.name.startswith("09_"))
    return nbs + ([clone / "notebooks" / "09_longer_training.ipynb"] if longer else [])


def _heartbeat(path: Path, stop: threading.Event) -> None:
    while not stop.is_set():
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(_now())
        os.replace(tmp, path)
        stop.wait(HEARTBEAT_S)


def run(clone: Path, state: Path, profile: str, longer: bool, execute=None) -> int:
    """Run (or resume) the notebooks of ``clone`` as the module docstring says; returns the first
    failing notebook's exit code, else 0. ``execute(notebook_path) -> int`` runs one notebook (default:
    the Makefile's papermill command with the clone's ``.venv``, then ``jupytext --sync``)."""
    clone, state = Path(clone).resolve(), Path(state)
    if "GARNET_CACHE" not in os.environ or Path(os.environ["GARNET_CACHE"]).resolve().is_relative_to(clone):
        raise SystemExit("set GARNET_CACHE to a folder outside the clone (kept between sittings)")
    (state / "done").mkdir(parents=True, exist_ok=True)
    log, beat = state / "log.txt", state / "heartbeat"
    lines = log.read_text().splitlines() if log.exists() else []
    last = next((s for s in reversed(lines) if s.startswith("==")), "")
    if " start " in last and beat.exists():
        # the heartbeat is rewritten every HEARTBEAT_S: a sitting cut off soon after a start may have
        # its last heartbeat before that start, and then ended at the start, as far as anyone knows
        started = LINE.match(last).group(1) if LINE.match(last) else ""
        with open(log, "a") as f:
            f.write(f"== {max(beat.read_text().strip(), started)} cut off (last heartbeat)\n")

    def papermill(nb: Path) -> int:
        py = clone / ".venv" / "bin"
        env = {**os.environ, "GARNET_PROFILE": profile, "GARNET_FIGURES": str(clone / "figures"), "MPLBACKEND": "Agg"}
        with open(state / f"pm_{nb.stem}.log", "a") as out:
            rel = str(nb.relative_to(clone))  # as the Makefile names it (papermill records the paths)
            rc = subprocess.run([str(py / "python"), "-m", "papermill", "--kernel", "garnet", rel, rel],
                                cwd=clone, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
        if rc == 0:
            rc = subprocess.run([str(py / "jupytext"), "--sync", str(nb.relative_to(clone))], cwd=clone,
                                stdout=subprocess.DEVNULL).returncode
        return rc

    if execute is None:
        if not (clone / ".venv" / ".installed").exists():
            with open(state / "make_env.log", "a") as out:
                if subprocess.run(["make", "-C", str(clone), "env"], stdout=out, stderr=subprocess.STDOUT).returncode:
                    raise SystemExit(f"make env failed in {clone}: see {state / 'make_env.log'}")
        execute = papermill
    stop = threading.Event()
    threading.Thread(target=_heartbeat, args=(beat, stop), daemon=True).start()
    try:
        for nb in notebooks(clone, longer):
            if (state / "done" / nb.stem).exists():
                continue
            subprocess.run(["git", "-C", str(clone), "checkout", "-q", "--", str(nb.relative_to(clone))], check=False)
            with open(log, "a") as f:
                f.write(f"== {_now()} start {nb.stem}\n")
            rc = execute(nb)
            with open(log, "a") as f:
                f.write(f"== {_now()} end {nb.stem} rc={rc}\n")
            write_segments(segments(log.read_text().splitlines(), profile), clone / "figures" / SEGMENTS_CSV)
            if rc != 0:
                return rc
            (state / "done" / nb.stem).touch()
        with open(log, "a") as f:
            f.write(f"== {_now()} all done\n")
        return 0
    finally:
        stop.set()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/sittings.py", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run or resume the notebooks, one sitting")
    r.add_argument("--clone", type=Path, required=True, help="a clone of the repository, with its .venv")
    r.add_argument("--state", type=Path, required=True, help="the log, heartbeat and done/ marks (outside the clone)")
    r.add_argument("--profile", default="cpu")
    r.add_argument("--longer", action="store_true", help="then notebook 09 (make longer)")
    s = sub.add_parser("segments", help="the log's sittings as a CSV")
    s.add_argument("log", type=Path)
    s.add_argument("--profile", default="cpu")
    s.add_argument("--out", type=Path, default=None, help="write the CSV here (default: print it)")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        return run(args.clone, args.state, args.profile, args.longer)
    rows = segments(args.log.read_text().splitlines(), args.profile)
    if args.out is None:
        w = csv.DictWriter(sys.stdout, fieldnames=SEGMENT_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    else:
        write_segments(rows, args.out)
        print(f"{len(rows)} sittings written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
