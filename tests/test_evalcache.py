"""The evaluation cache: a result is read back only for the very same inputs, EVAL_VERSION and
environment; entries no current key can reach are deleted."""
import os
import pickle
import sys
import time
import types

import numpy as np
import pytest
import torch

from garnet_lib import evalcache
from garnet_lib.camera import Grid
from garnet_lib.config import get_profile
from garnet_lib.data import ViewSequenceDataset
from garnet_lib.models import build_model
from garnet_lib.testing import synthetic_arrays


@pytest.fixture
def cache_on(isolated_cache, monkeypatch):
    monkeypatch.setenv("GARNET_EVAL_CACHE", "1")
    evalcache.reset_stats()
    return isolated_cache


calls = []


@evalcache.memoize("test_sum", skip=("progress",))
def _weighted_sum(values, weight: float = 1.0, progress: bool = False):
    calls.append(1)
    return {"sum": float(np.sum(values) * weight)}


def test_second_call_reads_back_and_other_inputs_compute(cache_on):
    calls.clear()
    x = np.arange(5.0)
    assert _weighted_sum(x) == {"sum": 10.0} and len(calls) == 1
    assert _weighted_sum(x, progress=True) == {"sum": 10.0} and len(calls) == 1  # skipped argument: same key
    assert _weighted_sum(x, 1.0) == {"sum": 10.0} and len(calls) == 1  # a default given explicitly: same key
    assert _weighted_sum(x, weight=2.0) == {"sum": 20.0} and len(calls) == 2
    assert _weighted_sum(x.astype(np.float32)) == {"sum": 10.0} and len(calls) == 3  # dtype is part of the value
    y = x.copy()
    y[0] = 1.0
    assert _weighted_sum(y) == {"sum": 11.0} and len(calls) == 4
    assert evalcache.stats() == {"hits": 2, "misses": 4, "uncached": 0}
    folder = evalcache.key_dir() / "test_sum"
    assert folder.parent.parent == cache_on / "results"
    assert folder.parent.name == f"v{evalcache.EVAL_VERSION}-{evalcache.environment_hash()}"
    assert len(list(folder.glob("*.pkl"))) == 4
    assert not list(folder.glob("*.tmp"))
    assert evalcache.summary() == "2 evaluations reused, 4 computed"


def test_unreadable_entry_is_computed_again(cache_on):
    calls.clear()
    x = np.arange(3.0)
    _weighted_sum(x)
    (path,) = (evalcache.key_dir() / "test_sum").glob("*.pkl")
    path.write_bytes(b"truncated")
    assert _weighted_sum(x) == {"sum": 3.0} and len(calls) == 2
    assert pickle.loads(path.read_bytes()) == {"sum": 3.0}  # rewritten


def test_off_and_unkeyable_arguments_compute_every_time(cache_on, monkeypatch):
    calls.clear()
    with pytest.raises(TypeError):  # a test's own function is not the library's code: not keyable, so the
        _weighted_sum([1, 2], weight=lambda: 1)  # call reaches the function uncached (which fails on it)
    monkeypatch.setenv("GARNET_EVAL_CACHE", "0")
    _weighted_sum([1, 2])
    _weighted_sum([1, 2])
    assert len(calls) == 3 and evalcache.stats() == {"hits": 0, "misses": 0, "uncached": 3}
    assert not (cache_on / "results").exists()
    with pytest.raises(evalcache.Uncacheable):
        evalcache.digest(lambda: 0)
    with pytest.raises(evalcache.Uncacheable):
        evalcache.digest(open(__file__))


def test_a_network_is_keyed_by_its_weights_and_settings_not_its_mode():
    from garnet_lib.evaluation import true_inputs

    torch.manual_seed(0)
    net = build_model("grnn_learnt_depth", get_profile("smoke"))
    d = evalcache.digest(net)
    net.train()
    assert evalcache.digest(net) == d  # evaluation sets eval mode itself
    twin = build_model("grnn_learnt_depth", get_profile("smoke"))
    twin.load_state_dict(net.state_dict())
    assert evalcache.digest(twin) == d
    keys = set()
    for depth, mask in [(True, False), (False, True), (True, True)]:
        with true_inputs(net, depth=depth, mask=mask):  # a replaced method changes what it computes
            keys.add(evalcache.digest(net))
    assert len(keys) == 3 and d not in keys
    assert evalcache.digest(net) == d  # restored
    with torch.no_grad():
        next(net.parameters()).view(-1)[0] += 1e-4
    assert evalcache.digest(net) != d


def test_a_networks_class_version_is_part_of_its_key(monkeypatch):
    """The ``version`` a model class carries (:func:`garnet_lib.models.model_version`, bumped when
    what it computes changes) enters the key even for the very same weights."""
    from garnet_lib.models import GRNN, model_version

    torch.manual_seed(0)
    net = build_model("grnn", get_profile("smoke"))
    d = evalcache.digest(net)
    monkeypatch.setattr(GRNN, "version", model_version("grnn") + 1, raising=False)  # default 1: no attribute
    assert model_version("grnn") == 2 and evalcache.digest(net) != d


def test_large_read_only_arrays_are_hashed_once_and_the_same():
    a = np.random.default_rng(0).random(300_000)  # 2.4 MB
    fresh = evalcache.digest(a)
    a.flags.writeable = False
    assert evalcache.digest(a) == fresh == evalcache.digest(a)  # remembered, same value
    assert id(a) in evalcache._array_digests
    b = a.copy()  # writeable: hashed each time
    assert evalcache.digest(b) == fresh and id(b) not in evalcache._array_digests


def test_evaluate_is_cached_and_keyed_by_the_data(cache_on):
    from garnet_lib.evaluation import evaluate_reference

    profile = get_profile("smoke")
    grid = Grid.from_config(profile.data)
    arrays = synthetic_arrays(profile, n=4)
    data = ViewSequenceDataset(arrays, profile.data, seq_len=3, walks_per_scene=1, seed=5)
    torch.manual_seed(0)
    net = build_model("grnn", profile).eval()
    kw = dict(threshold=0.4, grid=grid, batch_size=2, amp="off")
    first = evaluate_reference(net, data, **kw)
    again = evaluate_reference(net, data, **kw)
    assert evalcache.stats()["hits"] == 1 and evalcache.stats()["misses"] == 1
    for k in first:
        assert np.array_equal(first[k], again[k]) if isinstance(first[k], np.ndarray) else first[k] == again[k]
    other = ViewSequenceDataset(arrays, profile.data, seq_len=3, walks_per_scene=1, seed=6)  # other walks
    evaluate_reference(net, other, **kw)
    assert evalcache.stats() == {"hits": 1, "misses": 2, "uncached": 0}
    # what was read back is what the computation gives without the cache (_score is the wrapped one)
    from garnet_lib.evaluation import _score

    direct = _score.uncached(net, data, 0.4, {"reference": ("occupancy", None)}, batch_size=2, amp="off")
    np.testing.assert_array_equal(direct["reference"]["iou"], again["iou"])


def test_eval_version_is_read_at_call_time_and_names_the_folder(cache_on, monkeypatch):
    """``_weighted_sum`` was decorated at import; setting ``EVAL_VERSION`` afterwards (as a kernel
    that reloads the module does) gives its calls other keys at once, in another folder. The first
    write of the new version deletes the earlier version's folder; the earlier version, set back,
    keeps the later one's."""
    calls.clear()
    x = np.arange(6.0)
    version = evalcache.EVAL_VERSION
    _weighted_sum(x)
    first = evalcache.key_dir()
    assert _weighted_sum(x) == {"sum": 15.0} and len(calls) == 1
    monkeypatch.setattr(evalcache, "EVAL_VERSION", version + 1)
    assert _weighted_sum(x) == {"sum": 15.0} and len(calls) == 2  # a miss: recomputed
    assert _weighted_sum(x) == {"sum": 15.0} and len(calls) == 2
    second = evalcache.key_dir()
    assert second.name == first.name.replace(f"v{version}-", f"v{version + 1}-", 1)
    assert list((second / "test_sum").glob("*.pkl")) and not first.exists()
    monkeypatch.setattr(evalcache, "EVAL_VERSION", version)
    assert _weighted_sum(x) == {"sum": 15.0} and len(calls) == 3
    assert first.exists() and second.exists()
    assert evalcache.stats() == {"hits": 2, "misses": 3, "uncached": 0}
    with pytest.raises(ValueError, match="non-negative int"):
        evalcache.key_dir(version="1")


@pytest.mark.parametrize("library", [name for name, _, _ in evalcache.LIBRARIES])
def test_a_library_version_changes_the_key(library, cache_on, monkeypatch):
    """Each library that computes is keyed by its version (here: a stand-in imported module of
    another version); its folder changes with it."""
    calls.clear()
    x = np.arange(7.0)
    _weighted_sum(x)
    folder = evalcache.key_dir()
    module = {name: mod for name, mod, _ in evalcache.LIBRARIES}[library]
    monkeypatch.setitem(sys.modules, module, types.SimpleNamespace(__version__="0.0.other"))
    assert evalcache.environment()[library] == "0.0.other"
    _weighted_sum(x)
    assert len(calls) == 2 and evalcache.key_dir() != folder


def test_the_thread_count_changes_the_key(cache_on):
    calls.clear()
    x = np.arange(8.0)
    threads = torch.get_num_threads()
    other = 1 if threads != 1 else 2
    try:
        _weighted_sum(x)
        torch.set_num_threads(other)
        _weighted_sum(x)
        assert evalcache.environment()["threads"] == other
    finally:
        torch.set_num_threads(threads)
    _weighted_sum(x)
    assert len(calls) == 2 and evalcache.stats()["hits"] == 1


def _installed(dist):
    """The version of an installed distribution, ``None`` when it is not installed."""
    import importlib.metadata

    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


class _RefuseImports:
    """A ``sys.meta_path`` finder that fails any import of the given top-level modules."""

    def __init__(self, names):
        self.names = set(names)

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.names:
            raise ImportError(f"{name} was imported")
        return None


def test_library_versions_are_read_without_importing_and_agree_once_imported(monkeypatch):
    """With scikit-learn, scipy and Open3D not imported (and refused), the environment names their
    installed versions from the packages' metadata (Open3D's from ``open3d`` or ``open3d-cpu``);
    once they are imported, their ``__version__`` gives the same environment, so a key does not
    change when a notebook imports one of them between two calls."""
    import importlib.metadata

    from garnet_lib.utils import import_open3d

    lazy = ("sklearn", "scipy", "open3d")
    with monkeypatch.context() as m:
        for name in lazy:
            m.delitem(sys.modules, name, raising=False)
        m.setattr(sys, "meta_path", [_RefuseImports(lazy)] + sys.meta_path)
        before = evalcache.environment()
    import scipy
    import sklearn

    o3d = import_open3d()
    after = evalcache.environment()
    assert before == after
    assert after["scikit-learn"] == sklearn.__version__ and after["scipy"] == scipy.__version__
    assert after["open3d"] == o3d.__version__ and after["open3d"] in (_installed("open3d"), _installed("open3d-cpu"))
    assert importlib.metadata.version("torch") == after["torch"] == torch.__version__
    assert importlib.metadata.version("numpy") == after["numpy"] == np.__version__


def test_a_missing_library_is_keyed_as_absent(monkeypatch):
    monkeypatch.delitem(sys.modules, "no_such_lib_xyz", raising=False)
    assert evalcache.library_version("no_such_lib_xyz", ("no-such-dist-xyz",)) is None
    assert evalcache.library_version("numpy", ()) == np.__version__


def _fake_folder(root, name, age_days=0.0, entry=b"x" * 100):
    folder = root / name
    (folder / "score").mkdir(parents=True)
    (folder / "score" / "e.pkl").write_bytes(entry)
    t = time.time() - age_days * 86400
    os.utime(folder, (t, t))
    return folder


def test_the_first_write_prunes_what_no_current_key_reaches(cache_on):
    """Deleted at the first write of a process: earlier versions, the current version's folders of
    an environment unused for more than STALE_ENVIRONMENT_DAYS, the layout without versions, old
    temporary files. Kept: the current folder's entries, a recently used other environment (a
    concurrent run with another thread count), a later version (newer code's)."""
    calls.clear()
    root = cache_on / "results"
    v = evalcache.EVAL_VERSION
    current = evalcache.key_dir()
    _weighted_sum(np.arange(2.0))  # an entry of the current folder, written before the others exist
    evalcache._pruned.clear()  # as in a new process
    (current / "test_sum" / "a.pkl.123.tmp").write_bytes(b"old")
    old = time.time() - 2 * evalcache.STALE_TEMPORARY_S
    os.utime(current / "test_sum" / "a.pkl.123.tmp", (old, old))
    (current / "test_sum" / "b.pkl.456.tmp").write_bytes(b"a write in flight")
    earlier = _fake_folder(root, f"v{v - 1}-{'a' * 12}") if v > 0 else None
    recent = _fake_folder(root, f"v{v}-{'b' * 12}", age_days=evalcache.STALE_ENVIRONMENT_DAYS - 1)
    stale = _fake_folder(root, f"v{v}-{'c' * 12}", age_days=evalcache.STALE_ENVIRONMENT_DAYS + 1)
    later = _fake_folder(root, f"v{v + 1}-{'d' * 12}", age_days=100)
    legacy = _fake_folder(root, "score")
    _weighted_sum(np.arange(3.0))
    assert sorted(p.name for p in root.iterdir()) == sorted([current.name, recent.name, later.name])
    assert not stale.exists() and not legacy.exists() and (earlier is None or not earlier.exists())
    assert sorted(p.name for p in (current / "test_sum").iterdir() if p.suffix != ".pkl") == ["b.pkl.456.tmp"]
    assert len(list((current / "test_sum").glob("*.pkl"))) == 2
    again = _fake_folder(root, f"v{v}-{'e' * 12}", age_days=100)
    _weighted_sum(np.arange(4.0))  # pruned once per process and folder: not again
    assert again.exists() and len(calls) == 3
    import json

    written = json.loads((current / "environment.json").read_text())
    assert written == {"EVAL_VERSION": v, **evalcache.environment()}


def test_evict_deletes_the_least_recently_used_beyond_the_cap(cache_on):
    calls.clear()
    for i in range(4):
        _weighted_sum(np.arange(float(i + 2)))
    paths = sorted((evalcache.key_dir() / "test_sum").glob("*.pkl"), key=lambda p: p.stat().st_mtime)
    assert len(paths) == 4
    t0 = time.time() - 1000
    for i, p in enumerate(paths):  # written in order: 0 is the least recently used
        os.utime(p, (t0 + i, t0 + i))
    first = pickle.loads(paths[0].read_bytes())
    assert _weighted_sum(np.arange(2.0)) == first == {"sum": 1.0} and len(calls) == 4  # a hit on the oldest...
    assert paths[0].stat().st_mtime > t0 + 100  # ...refreshes it
    size = paths[0].stat().st_size
    total = sum(p.stat().st_size for p in paths)
    out = evalcache.evict(keep_bytes=total - size)  # one entry too many: the least recently used goes
    assert [p.exists() for p in paths] == [True, False, True, True]
    assert out["kept_entries"] == 3 and out["kept_bytes"] == total - size and out["freed_bytes"] == size
    out = evalcache.evict()  # no cap: nothing of the current folder goes
    assert out["kept_entries"] == 3 and out["removed"] == []
    out = evalcache.evict(keep_bytes=0)
    assert out["kept_entries"] == 0 and not list(evalcache.key_dir().glob("*/*.pkl"))
    _weighted_sum(np.arange(2.0))
    assert len(calls) == 5  # recomputed
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="keep_bytes"):
            evalcache.evict(keep_bytes=bad)


def test_the_stored_key_is_call_key_of_the_bound_arguments(cache_on):
    calls.clear()
    x = np.arange(4.0)
    _weighted_sum(x, weight=3.0, progress=True)
    (path,) = (evalcache.key_dir() / "test_sum").glob("*.pkl")
    fn = _weighted_sum.uncached
    assert path.stem == evalcache.call_key(fn, (x,), {"weight": 3.0}, skip=("progress",))
    assert path.stem == evalcache.call_key(fn, (x, 3.0, False), {}, skip=("progress",))
    assert path.stem != evalcache.call_key(fn, (x,), {"weight": 3.0})  # progress counted: another key
    assert path.stem != evalcache.call_key(fn, (x,), {"weight": 3.0}, skip=("progress",),
                                           version=evalcache.EVAL_VERSION + 1)
    with pytest.raises(ValueError, match="has no arguments"):
        evalcache.memoize("bad", skip=("nope",))(fn)
    for kind in ("", "a/b", ".hidden"):
        with pytest.raises(ValueError, match="kind must be"):
            evalcache.memoize(kind)
