"""Fixtures shared by the test modules."""
import pytest


@pytest.fixture
def isolated_cache(tmp_path, monkeypatch):
    """A fresh ``$GARNET_CACHE`` under ``tmp_path``, outside any torchrun environment."""
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "cache"))
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    return tmp_path / "cache"


@pytest.fixture(autouse=True)
def _no_evaluation_cache(monkeypatch):
    """Tests compute every evaluation (``$GARNET_EVAL_CACHE=0``): they must not read results cached
    by a notebook run nor write into the workbook's cache. ``tests/test_evalcache.py`` turns it on
    in an isolated cache."""
    monkeypatch.setenv("GARNET_EVAL_CACHE", "0")
