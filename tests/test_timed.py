"""tools/timed.py: a command timed in a clone, its row (tree, commit, wall time, peak memory, status)."""
import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("timed", Path(__file__).resolve().parents[1] / "tools" / "timed.py")
timed = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("timed", timed)
_spec.loader.exec_module(timed)


@pytest.fixture
def clone(tmp_path):
    repo = tmp_path / "clone"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run(git + ["init", "-q"], check=True)
    (repo / "a.txt").write_text("a\n")
    subprocess.run(git + ["add", "a.txt"], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "a"], check=True)
    head = subprocess.run(git + ["rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
    return repo, head


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_timed_command_records_its_tree_commit_status_time_and_peak_memory(clone, tmp_path):
    repo, head = clone
    out = tmp_path / "command_costs.csv"
    # a child that holds 300 MB (touched) for 0.5 s, then exits 3
    prog = "import time; b = bytearray(300 * 2**20); b[::4096] = b'x' * len(b[::4096]); time.sleep(0.5); raise SystemExit(3)"
    # in a process of its own, as it is used: the peak is over that process's children only
    rc = subprocess.run([sys.executable, timed.__file__, "--out", str(out), "--cwd", str(repo), "--",
                         sys.executable, "-c", prog]).returncode
    assert rc == 3
    (row,) = _rows(out)
    assert list(row) == timed.COLUMNS
    assert row["tree"] == "fresh clone" and row["commit"] == head[:12] and row["rc"] == "3"
    assert row["cpu"] == ""  # no .venv in the clone: nothing to ask the kind of
    assert float(row["wall_s"]) >= 0.5 and row["wall_min"] == f"{float(row['wall_s']) / 60:.1f}"
    assert 300 <= float(row["peak_rss_mb"]) < 1000
    assert row["peak_rss_gb"] == f"{float(row['peak_rss_mb']) / 1024:.1f}"
    (repo / "build").mkdir()
    (repo / "build" / "x").write_text("left over\n")  # an untracked (or ignored) file: not a fresh clone
    assert timed.main(["--out", str(out), "--cwd", str(repo), "--", "true"]) == 0
    first, second = _rows(out)
    assert first == row and second["tree"] == "used tree" and second["rc"] == "0"


def test_a_csv_of_other_columns_or_no_command_is_refused(clone, tmp_path):
    repo, _ = clone
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(SystemExit, match="expected the columns"):
        timed.main(["--out", str(bad), "--cwd", str(repo), "--", "true"])
    assert bad.read_text() == "a,b\n1,2\n"  # left as it was
    with pytest.raises(SystemExit, match="no command given"):
        timed.main(["--out", str(tmp_path / "c.csv"), "--cwd", str(repo)])


def test_the_cpu_model_is_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel name\t: AMD EPYC\n\n"
                    "processor\t: 1\nmodel name\t: other\n")
    assert timed.cpu_model(info) == "AMD EPYC (family 25)"
    assert timed.cpu_model(tmp_path / "missing") == ""
