"""tools/sittings.py: a run of the notebooks over several sittings, and its log read back as sittings."""
import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from garnet_lib import runcost

_spec = importlib.util.spec_from_file_location(
    "sittings", Path(__file__).resolve().parents[1] / "tools" / "sittings.py")
sittings = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("sittings", sittings)
_spec.loader.exec_module(sittings)


LOG = """\
make env output, not a log line
== 2026-12-17 07:41:11 start 01_data_rendering
== 2026-12-17 07:46:20 end 01_data_rendering rc=0
== 2026-12-17 07:46:46 start 03_recurrent_training
== 2026-12-17 09:36:00 cut off (stopped by hand)
== 2026-12-17 09:52:57 start 03_recurrent_training
== 2026-12-17 09:55:00 cut off
== 2026-12-17 10:13:20 start 03_recurrent_training
== 2026-12-17 12:13:20 end 03_recurrent_training rc=0
== 2026-12-17 12:13:25 start 04_segmentation_clustering
== 2026-12-17 12:14:25 end 04_segmentation_clustering rc=1
"""


def test_the_log_reads_back_as_sittings_with_their_wall_times():
    rows = sittings.segments(LOG.splitlines(), "cpu")
    assert [(r["notebook"], r["ended"]) for r in rows] == [
        ("01_data_rendering", "finished"), ("03_recurrent_training", "cut off: stopped by hand"),
        ("03_recurrent_training", "cut off"), ("03_recurrent_training", "finished"),
        ("04_segmentation_clustering", "failed (rc 1)")]
    # worked by hand: 5 min 9 s; 1 h 49 min 14 s; 2 min 3 s; 2 h; 1 min
    assert [r["wall_s"] for r in rows] == [309.0, 6554.0, 123.0, 7200.0, 60.0]
    assert [r["wall_min"] for r in rows] == [5.2, 109.2, 2.0, 120.0, 1.0]
    assert {r["profile"] for r in rows} == {"cpu"}


@pytest.mark.parametrize("log, match", [
    ("== 2026-12-17 07:41:11 start a\n== 2026-12-17 07:42:11 start b\n", "b starts while a"),
    ("== 2026-12-17 07:41:11 end a rc=0\n", "never started"),
    ("== 2026-12-17 07:41:11 start a\n== 2026-12-17 07:42:11 end b rc=0\n", "open sitting is a's"),
    ("== 2026-12-17 07:41:11 start a\n== 2026-12-17 07:40:11 cut off\n", "before it started"),
    ("== yesterday start a\n", "line 1 is not"),
])
def test_a_log_that_does_not_add_up_is_refused_with_its_line(log, match):
    with pytest.raises(ValueError, match=match):
        sittings.segments(log.splitlines())


def test_segments_csv_is_written_whole(tmp_path):
    rows = sittings.segments(LOG.splitlines())
    path = tmp_path / "figures" / "run_segments.csv"
    sittings.write_segments(rows, path)
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert [r["wall_s"] for r in back] == [str(r["wall_s"]) for r in rows]
    assert list(back[0]) == sittings.SEGMENT_COLUMNS and [p.name for p in path.parent.iterdir()] == ["run_segments.csv"]


def _clone(tmp_path) -> Path:
    clone = tmp_path / "clone"
    (clone / "notebooks").mkdir(parents=True)
    for name in ("01_a", "02_b", "03_c", "09_longer_training"):
        (clone / "notebooks" / f"{name}.ipynb").write_text(f"committed {name}\n")
    git = ["git", "-C", str(clone), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(clone)], check=True)
    subprocess.run(git + ["add", "."], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "notebooks"], check=True)
    return clone


def test_a_cut_off_sitting_resumes_where_it_stopped(tmp_path, monkeypatch):
    """Sitting one finishes 01 and dies inside 02 after writing half of it; sitting two logs the cut-off
    at the last heartbeat, restores 02 from git, runs 02 and 03 (not 01 again, not 09 without --longer)."""
    clone, state = _clone(tmp_path), tmp_path / "state"
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "cache"))
    ran, seen = [], {}

    class Killed(BaseException):
        pass

    def first(nb):
        ran.append(nb.stem)
        if nb.stem == "02_b":
            nb.write_text("half-written")
            raise Killed
        return 0

    with pytest.raises(Killed):
        sittings.run(clone, state, "cpu", longer=False, execute=first)
    assert (state / "heartbeat").exists() and (state / "done" / "01_a").exists()

    def second(nb):
        ran.append(nb.stem)
        seen[nb.stem] = nb.read_text()
        if nb.stem == "03_c":  # the sittings so far, 02's cut-off one included, are in its figures already
            seen["segments"] = (clone / "figures" / "run_segments.csv").read_text().count("02_b")
        return 0

    assert sittings.run(clone, state, "cpu", longer=False, execute=second) == 0
    assert ran == ["01_a", "02_b", "02_b", "03_c"]
    assert seen["02_b"] == "committed 02_b\n"  # restored before it ran again
    assert seen["segments"] == 2
    rows = sittings.segments((state / "log.txt").read_text().splitlines())
    assert [(r["notebook"], r["ended"]) for r in rows] == [
        ("01_a", "finished"), ("02_b", "cut off: last heartbeat"), ("02_b", "finished"), ("03_c", "finished")]
    assert (state / "log.txt").read_text().rstrip().endswith("all done")
    with open(clone / "figures" / "run_segments.csv", newline="") as f:  # for the notebooks after each one
        assert [(r["notebook"], r["ended"]) for r in csv.DictReader(f)] == [(r["notebook"], r["ended"]) for r in rows]
    assert sittings.SEGMENTS_CSV == runcost.SEGMENTS_CSV


def test_a_failing_notebook_stops_the_run_and_the_cache_must_be_outside_the_clone(tmp_path, monkeypatch):
    clone, state = _clone(tmp_path), tmp_path / "state"
    monkeypatch.setenv("GARNET_CACHE", str(clone / ".cache"))
    with pytest.raises(SystemExit, match="outside the clone"):
        sittings.run(clone, state, "cpu", longer=True, execute=lambda nb: 0)
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "cache"))
    ran = []
    assert sittings.run(clone, state, "cpu", longer=True, execute=lambda nb: ran.append(nb.stem) or (2 if nb.stem == "02_b" else 0)) == 2
    assert ran == ["01_a", "02_b"] and not (state / "done" / "02_b").exists()
    ran.clear()
    assert sittings.run(clone, state, "cpu", longer=True, execute=lambda nb: ran.append(nb.stem) or 0) == 0
    assert ran == ["02_b", "03_c", "09_longer_training"]
