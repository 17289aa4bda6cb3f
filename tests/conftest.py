"""Fixtures shared by the test modules."""
import pytest


@pytest.fixture
def isolated_cache(tmp_path, monkeypatch):
    """A fresh ``$GARNET_CACHE`` under ``tmp_path``, outside any torchrun environment."""
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "cache"))
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    return tmp_path / "cache"
