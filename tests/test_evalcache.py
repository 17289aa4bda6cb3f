"""The evaluation cache: a result is read back only for the very same inputs, code and environment."""
import pickle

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
    assert len(list((cache_on / "results" / "test_sum").glob("*.pkl"))) == 4
    assert not list((cache_on / "results" / "test_sum").glob("*.tmp"))


def test_unreadable_entry_is_computed_again(cache_on):
    calls.clear()
    x = np.arange(3.0)
    _weighted_sum(x)
    (path,) = (cache_on / "results" / "test_sum").glob("*.pkl")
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


def test_code_digest_leaves_out_only_presentation_modules():
    from pathlib import Path

    pkg = Path(evalcache.__file__).parent
    assert all((pkg / m).exists() for m in evalcache.PRESENTATION_MODULES)
    for m in ("evaluation.py", "metrics.py", "models/grnn.py", "evalcache.py"):
        assert (pkg / m).exists() and m not in evalcache.PRESENTATION_MODULES
    assert len(evalcache.code_digest()) == 40


def test_code_text_ignores_comments_and_docstrings_not_code():
    base = 'def f(x):\n    """Doc."""\n    return x + 1  # one\n'
    same = 'def f(x):\n    """Another doc,\n    longer."""\n\n    return x + 1\n'
    other = 'def f(x):\n    """Doc."""\n    return x + 2\n'
    only_doc = 'def f(x):\n    """Doc."""\n'
    assert evalcache.code_text(base) == evalcache.code_text(same)
    assert evalcache.code_text(base) != evalcache.code_text(other)
    assert evalcache.code_text(only_doc) != evalcache.code_text(base)
    assert evalcache.code_text('"""A module\'s docstring."""\ny = 1\n') == evalcache.code_text("y = 1\n")
    assert evalcache.code_text('y = 1\n"not first: a statement"\n') != evalcache.code_text("y = 1\n")


def test_the_stored_key_is_call_key_of_the_bound_arguments(cache_on):
    calls.clear()
    x = np.arange(4.0)
    _weighted_sum(x, weight=3.0, progress=True)
    (path,) = (cache_on / "results" / "test_sum").glob("*.pkl")
    fn = _weighted_sum.uncached
    assert path.stem == evalcache.call_key(fn, (x,), {"weight": 3.0}, skip=("progress",))
    assert path.stem == evalcache.call_key(fn, (x, 3.0, False), {}, skip=("progress",))
    assert path.stem != evalcache.call_key(fn, (x,), {"weight": 3.0})  # progress counted: another key
    with pytest.raises(ValueError, match="has no arguments"):
        evalcache.memoize("bad", skip=("nope",))(fn)
