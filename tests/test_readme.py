"""The README's results section (``garnet_lib.readme``): generated from ``figures/``, never stale, no
typed numbers, and ``--check`` exits 1 on a stale README."""
import csv
import functools
import re
import shutil

import pytest

from garnet_lib import readme, runcost
from garnet_lib.utils import REPO_ROOT

FIGURES = REPO_ROOT / "figures"
README = REPO_ROOT / "README.md"
NUMBER = re.compile(r"\d+(?:\.\d+)?")


def _csv_cells(paths) -> list[str]:
    """Every header and cell of the CSV files ``paths``."""
    cells = []
    for path in paths:
        with open(path, newline="") as f:
            for row in csv.reader(f):
                cells += row
    return cells


def _allowed_numbers(paths) -> set[str]:
    """The numbers a section read from ``paths`` may show: every number written in a cell (or a header),
    every numeric cell rounded to 0-3 decimals, and the counts ``0..n`` of rows (``n`` the longest file)."""
    cells = _csv_cells(paths)
    allowed = {tok for c in cells for tok in NUMBER.findall(c)}
    for c in cells:
        try:
            v = float(c)
        except ValueError:
            continue
        allowed |= {f"{abs(v):.{d}f}" for d in range(4)}
    longest = max(sum(1 for _ in open(p)) for p in paths)
    return allowed | {str(i) for i in range(longest + 1)}


def _write_csv(folder, stem: str, header: list[str], rows: list[dict]) -> None:
    """Write ``<folder>/<stem>.csv`` with ``header`` and ``rows``."""
    with open(folder / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header)
        w.writeheader()
        w.writerows(rows)


def _numbers_outside_code(text: str) -> list[str]:
    """The numbers of ``text`` outside `code spans` (file names, commands, notebook names)."""
    return NUMBER.findall(re.sub(r"`[^`]*`", " ", text))


def test_committed_readme_section_is_what_the_committed_figures_give():
    got = readme.section(README.read_text())
    want = readme.render(FIGURES)
    assert got == want, readme.STALE


def test_rendering_is_deterministic():
    assert readme.render(FIGURES) == readme.render(FIGURES)


def test_every_number_in_the_section_comes_from_a_csv_it_read():
    text, paths = readme.render_with_sources(FIGURES)
    assert {p.name for p in paths} >= {"table1.csv", "results_claims.csv", "results_costs.csv", "run_costs.csv"}
    allowed = _allowed_numbers(paths)
    typed = sorted({n for n in _numbers_outside_code(text) if n not in allowed})
    assert not typed, f"numbers in the generated section that no CSV it read holds: {typed}"


def test_the_no_typed_numbers_check_catches_a_typed_number():
    text, paths = readme.render_with_sources(FIGURES)
    assert "123.457" not in _allowed_numbers(paths)
    assert "123.457" in _numbers_outside_code(text + "\nSomeone typed 123.457 here.\n")


def _copy_with(tmp_path, stem: str, match: dict, column: str, value: str):
    """A copy of ``figures/`` in which ``column`` of the row of ``<stem>.csv`` matching ``match`` is ``value``."""
    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    path = figs / f"{stem}.csv"
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames, list(reader)
    hits = [r for r in rows if all(r[k] == v for k, v in match.items())]
    assert len(hits) == 1, (stem, match)
    hits[0][column] = value
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return figs


@pytest.mark.parametrize("stem, match, column, value, shown", [
    ("table1", {"method": "ours+gt depth", "source": "ours"}, "single_view_1", "0.9876", "0.99 / "),
    ("results_costs", {"notebook": "03_recurrent_training"}, "empty_min", "123.456", "123.5 ("),
    ("results_claims", {"table": "table2"}, "verdict", "reversed", "sub-scenes (`table2`): **reversed**"),
    ("run_costs", {"notebook": "04_segmentation_clustering", "caches": "empty"}, "cpu", "SVE", "`SVE`"),
    ("09_longer_training", {"model": "LSM", "budget": "longer"}, "kept", "4875", "LSM 750 → 4875 iterations"),
    ("09_answers", {"comparison": "LSM − ours+gt depth"}, "verdict", "not resolved",
     "LSM − ours+gt depth (1) -0.277 [-0.301, -0.255]: **not resolved**"),
])
def test_a_changed_csv_value_changes_the_section(tmp_path, stem, match, column, value, shown):
    before = readme.render(FIGURES)
    assert shown not in before
    after = readme.render(_copy_with(tmp_path, stem, match, column, value))
    assert after != before
    assert shown in after


def test_the_from_empty_dates_are_those_of_make_reproduce_not_make_longer(tmp_path):
    figs = _copy_with(tmp_path, "run_costs", {"notebook": "09_longer_training", "caches": "empty"},
                      "finished_utc", "2027-01-01 00:00")
    text = readme.render(figs)
    between = re.search(r"The runs from empty caches finished between [^.]*\.", text).group(0)
    assert "2027-01-01" not in between
    assert "`09_longer_training` (not part of `make reproduce`), from empty, " in text and "finished 2027-01-01 00:00 UTC" in text


def test_each_kind_of_run_shows_its_commits_with_their_notebooks(tmp_path):
    # the runs the section counts: a run over several sittings is one run from empty (runcost.recorded_runs)
    rows = [r for r in runcost.recorded_runs(FIGURES / "run_costs.csv") if r["profile"] == "cpu"]
    empty = {r["commit"] for r in rows if r["caches"] == "empty" and r["notebook"] != "09_longer_training"}
    figs = _copy_with(tmp_path, "run_costs", {"notebook": "04_segmentation_clustering", "caches": "empty"}, "commit", "abcdef")
    said = re.search(r"Their commits, the code each run measured: from empty caches ([^;]*);", readme.render(figs)).group(1)
    assert "`abcdef` (`04`)" in said
    assert all(f"`{c}`" in said for c in empty)
    # a notebook that owns no cache (`none`) fills the table's column from that run, so its commit is named too
    assert all(f"`{r['commit']}`" in said for r in rows if r["caches"] == "none")
    counted = [r for r in rows if r["caches"] in ("empty", "none") and r["notebook"] != "09_longer_training"]
    others = sorted(r["notebook"][:2] for r in counted if r["notebook"] != "04_segmentation_clustering")
    if len({r["commit"] for r in counted}) == 1:  # the others' one commit, listed with its notebooks now that it is not all
        assert f"`{counted[0]['commit']}` (" + ", ".join(f"`{n}`" for n in others) + ")" in said


def test_the_avx2_pointer_goes_when_an_avx2_run_is_recorded(tmp_path):
    if "No run on an `AVX2` CPU" not in readme.render(FIGURES):
        pytest.skip("the committed run already records an AVX2 run")
    figs = _copy_with(tmp_path, "run_costs", {"notebook": "01_data_rendering", "caches": "empty"}, "cpu", "AVX2")
    assert "No run on an `AVX2` CPU" not in readme.render(figs)


def test_a_missing_csv_names_the_notebook_that_writes_it(tmp_path):
    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    (figs / "table4.csv").unlink()
    with pytest.raises(readme.MissingFigures, match="table4.csv is missing.*04_segmentation_clustering"):
        readme.render(figs)


def test_a_missing_column_is_named(tmp_path):
    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    path = figs / "results_claims.csv"
    path.write_text(path.read_text().replace("verdict", "outcome", 1))
    with pytest.raises(readme.MissingFigures, match="results_claims.csv has no column verdict.*08_results"):
        readme.render(figs)


def test_splice_replaces_only_the_section_and_needs_both_markers():
    doc = f"# title\n\nprose 1.5\n\n{readme.BEGIN}\nold 0.1\n{readme.END}\n\nmore prose\n"
    new = readme.splice(doc, "new\n")
    assert new == f"# title\n\nprose 1.5\n\n{readme.BEGIN}\nnew\n{readme.END}\n\nmore prose\n"
    assert readme.section(new) == "new\n"
    assert readme.splice(new, "new\n") == new
    with pytest.raises(ValueError, match="one line"):
        readme.section("no markers here\n")
    with pytest.raises(ValueError, match="one line"):
        readme.section(f"{readme.END}\n{readme.BEGIN}\n")


def test_check_exits_1_on_a_stale_readme_and_0_once_rewritten(tmp_path, capsys):
    path = tmp_path / "README.md"
    path.write_text(f"# t\n\n{readme.BEGIN}\nhand-typed 0.42\n{readme.END}\ntail\n")
    assert readme.main(["--figures", str(FIGURES), "--readme", str(path), "--check"]) == 1
    assert readme.STALE in capsys.readouterr().err
    assert "hand-typed" in path.read_text()  # --check writes nothing

    assert readme.main(["--figures", str(FIGURES), "--readme", str(path)]) == 0
    text = path.read_text()
    assert text.startswith(f"# t\n\n{readme.BEGIN}\n") and text.endswith(f"{readme.END}\ntail\n")
    assert readme.section(text) == readme.render(FIGURES)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]  # no temporary file left
    assert readme.main(["--figures", str(FIGURES), "--readme", str(path), "--check"]) == 0


def test_check_exits_2_without_markers(tmp_path, capsys):
    path = tmp_path / "README.md"
    path.write_text("# no markers\n")
    assert readme.main(["--figures", str(FIGURES), "--readme", str(path), "--check"]) == 2
    assert "one line" in capsys.readouterr().err


def test_the_eight_claims_before_and_after_are_shown_from_their_csv(tmp_path):
    """Notebook 08's change table (claims.change_table) reaches the section, numbers from its CSV only."""
    from garnet_lib import claims

    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    (figs / "results_changes.csv").unlink(missing_ok=True)
    assert "before and after" not in readme.render(figs)
    claims.change_table(figs, before_path=FIGURES / claims.BEFORE_CSV, out_dir=figs)
    text, paths = readme.render_with_sources(figs)
    assert figs / "results_changes.csv" in paths
    with open(FIGURES / claims.BEFORE_CSV, newline="") as f:
        first = next(csv.DictReader(f))
    assert f"| C1 | {first['claim']} | {first['verdict']} |" in text and f"commit `{first['commit']}`" in text
    allowed = _allowed_numbers(paths)
    assert not sorted({n for n in _numbers_outside_code(text) if n not in allowed})


def test_sittings_and_a_saved_estimate_reach_the_section_with_numbers_from_their_csvs(tmp_path):
    """tools/sittings.py's run_segments.csv and a saved estimate with its comparison to the run
    (garnet_lib.estimate.compare_to_run) are shown when present, every number from a CSV read."""
    from garnet_lib.estimate import COMPARISON_COLUMNS, ESTIMATE_COLUMNS

    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    for stem in ("run_segments", "estimate", "estimate_vs_run"):
        (figs / f"{stem}.csv").unlink(missing_ok=True)
    plain = readme.render(figs)
    assert "**Sittings.**" not in plain and "make estimate` before the run" not in plain

    write = functools.partial(_write_csv, figs)
    write("run_segments", ["notebook", "profile", "started_utc", "ended_utc", "wall_s", "wall_min", "ended"],
          [{"notebook": "03_recurrent_training", "profile": "cpu", "started_utc": "2026-12-17 07:46:46",
            "ended_utc": "2026-12-17 09:36:00", "wall_s": 6554.0, "wall_min": 109.2, "ended": "cut off: by hand"},
           {"notebook": "03_recurrent_training", "profile": "cpu", "started_utc": "2026-12-17 10:13:20",
            "ended_utc": "2026-12-17 12:13:20", "wall_s": 7200.0, "wall_min": 120.0, "ended": "finished"},
           {"notebook": "01_data_rendering", "profile": "cpu", "started_utc": "2026-12-17 07:41:11",
            "ended_utc": "2026-12-17 07:46:20", "wall_s": 309.0, "wall_min": 5.2, "ended": "finished"}])
    write("estimate", ESTIMATE_COLUMNS,
          [{"notebook": "03_recurrent_training", "profile": "cpu", "empty_s": 16620.0, "cached_s": 624.0,
            "results_s": 42.0, "basis_cpu": "AVX512+bf16", "basis_ours_s_it": 0.2771, "cpu": "AVX2",
            "ours_s_it": 1.7541, "host": "host speed gauge 93 GFLOP/s, steal 1%", "estimated_utc": "2026-12-17 07:30",
            "commit": "8378e61bb579"}])
    write("estimate_vs_run", COMPARISON_COLUMNS,
          [{"notebook": "03_recurrent_training", "kind": "empty", "estimated_s": 16620.0, "measured_s": 13754.0,
            "estimated_min": 277.0, "measured_min": 229.2, "error_pct": 20.8, "measured_from": "2 sittings summed"},
           {"notebook": "total", "kind": "empty", "estimated_s": 16620.0, "measured_s": 13754.0,
            "estimated_min": 277.0, "measured_min": 229.2, "error_pct": 20.8, "measured_from": "the 1 notebooks"}])
    text, paths = readme.render_with_sources(figs)
    assert {figs / f"{s}.csv" for s in ("run_segments", "estimate", "estimate_vs_run")} <= set(paths)
    assert "`03_recurrent_training` 109.2 (cut off: by hand), 120.0 (finished)." in text
    assert "01_data_rendering` 5.2" not in text  # one sitting: its run_costs row says it all
    assert "| `03_recurrent_training` | 277.0 / 229.2 (+20.8%) | - | - |" in text
    assert "ours took 0.277 s per iteration, to 1.754 here" in text
    allowed = _allowed_numbers(paths)
    assert not sorted({n for n in _numbers_outside_code(text) if n not in allowed})


def test_an_estimate_on_another_cpu_kind_and_timed_commands_reach_the_section(tmp_path):
    """A saved estimate on a CPU kind no run used (``estimate_on_*.csv``, with its total row) and the
    commands timed by tools/timed.py (``command_costs.csv``) are listed when present, every number from
    a CSV read, rows in file order; without them the section says nothing of them."""
    import importlib.util

    from garnet_lib.estimate import ESTIMATE_COLUMNS

    spec = importlib.util.spec_from_file_location("timed", REPO_ROOT / "tools" / "timed.py")
    timed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(timed)
    figs = tmp_path / "figures"
    shutil.copytree(FIGURES, figs, ignore=shutil.ignore_patterns("*.png", "*.ply"))
    for p in list(figs.glob(f"{readme.OTHER_KIND_ESTIMATE}*.csv")) + [figs / "command_costs.csv"]:
        p.unlink(missing_ok=True)
    plain = readme.render(figs)
    assert "**Estimated on another CPU kind**" not in plain and "**Commands timed**" not in plain

    common = {"profile": "cpu", "basis_cpu": "AVX512+bf16", "basis_until": "2026-12-24 12:36", "basis_ours_s_it": 0.3291,
              "cpu": "AVX9", "ours_s_it": 1.4286, "host": "host speed gauge 136 GFLOP/s, steal 0%",
              "estimated_utc": "2026-12-24 19:00", "commit": "0123456789ab"}
    write = functools.partial(_write_csv, figs)
    write("estimate_on_avx9", ESTIMATE_COLUMNS,
          [{**common, "notebook": "03_recurrent_training", "empty_s": 16554.0, "cached_s": 606.0, "results_s": 24.0,
            "empty_min": 275.9, "cached_min": 10.1, "results_min": 0.4},
           {**common, "notebook": "02_unprojection_walkthrough", "empty_s": "", "cached_s": 2.3, "results_s": 2.3,
            "empty_min": "", "cached_min": 0.0, "results_min": 0.0},
           {**common, "notebook": "09_longer_training", "empty_s": 17742.0, "cached_s": "", "results_s": "",
            "empty_min": 295.7, "cached_min": "", "results_min": ""},
           {**common, "notebook": "total", "empty_s": 16556.3, "cached_s": 608.3, "results_s": 26.3,
            "empty_min": 275.9, "cached_min": 10.1, "results_min": 0.4}])
    write("command_costs", timed.COLUMNS,
          [{"command": "make test", "tree": "fresh clone", "commit": "0123456789ab", "cpu": "AVX9",
            "cpu_model": "AMD EPYC (family 25)", "wall_s": 731.0, "wall_min": 12.2, "peak_rss_mb": 4137,
            "peak_rss_gb": 4.0, "rc": 0, "finished_utc": "2026-12-24 19:30"},
           {"command": "make reproduce PROFILE=smoke", "tree": "fresh clone", "commit": "0123456789ab", "cpu": "",
            "cpu_model": "", "wall_s": 190.0, "wall_min": 3.2, "peak_rss_mb": 2150, "peak_rss_gb": 2.1, "rc": 2,
            "finished_utc": "2026-12-24 19:40"}])
    text, paths = readme.render_with_sources(figs)
    assert {figs / "estimate_on_avx9.csv", figs / "command_costs.csv"} <= set(paths)
    assert "`make estimate` on `AVX9`, where no run is recorded" in text
    assert "ours took 0.329 s per iteration, to 1.429 there" in text
    assert "| `03_recurrent_training` | 275.9 | 10.1 | 0.4 |" in text
    assert "| `02_unprojection_walkthrough` | - | 0.0 | 0.0 |" in text
    assert "| `09_longer_training` (`make longer`) | 295.7 | - | - |" in text
    assert "| **total** (`make reproduce`) | 275.9 | 10.1 | 0.4 |" in text
    assert "(one made on such a CPU is below)" not in text  # AVX9 is not AVX2
    assert ("| `make test` | fresh clone | `0123456789ab` | AVX9 (AMD EPYC (family 25)) | 12.2 | 4.0 | 0 | "
            "2026-12-24 19:30 |") in text
    assert "| `make reproduce PROFILE=smoke` | fresh clone | `0123456789ab` | unrecorded (unrecorded) | 3.2 | 2.1 | 2 |" in text
    assert text.index("`make test`") < text.index("`make reproduce PROFILE=smoke` |")
    allowed = _allowed_numbers(paths)
    assert not sorted({n for n in _numbers_outside_code(text) if n not in allowed})
    src = figs / "estimate_on_avx9.csv"
    (figs / "estimate_on_avx2.csv").write_text(src.read_text().replace("AVX9", "AVX2"))
    src.unlink()
    if "No run on an `AVX2` CPU" in text:
        assert "(one made on such a CPU is below)" in readme.render(figs)
