"""Evaluation results kept on disk, keyed by everything they are computed from.

A notebook re-executed with its checkpoints cached still spends most of its time scoring the same
networks on the same test sequences (notebook 05's exhaustive view search alone is about 7 minutes
on the cpu profile). :func:`memoize` wraps such a scoring function: its result is stored as
``<cache>/results/<kind>/<key>.pkl`` (:func:`results_dir`), and a later call whose key matches
reads it back instead of computing. The key is a SHA-1 over

- every argument, bound to the function's signature with its defaults (:func:`digest`): a network by
  its class, every parameter and buffer (dtype, shape, device, bytes) and the plain settings of each
  of its submodules (including any method replaced on an instance, e.g.
  :func:`garnet_lib.evaluation.true_inputs`); a data set by its arrays and settings (walk seeds,
  noise); numbers, strings, arrays, dataclasses and the library's own objects by value;
- the code of every computational module of ``garnet_lib`` (all but :data:`PRESENTATION_MODULES`;
  its syntax tree, so comments and docstrings do not count), so that any change to how anything is
  computed recomputes every result;
- the versions of torch and numpy, the CPU capability torch's kernels use and torch's thread count
  (they can change the last bits of a float sum).

An argument :func:`digest` does not know (a notebook's own function, an open file, a generator of
unknown state) makes that call run uncached, never share a key. Set ``GARNET_EVAL_CACHE=0`` to turn
the cache off. Entries are written to a temporary file and renamed (:func:`garnet_lib.utils.atomic_path`);
an unreadable entry is computed again and rewritten. :func:`stats` counts hits, misses and uncached
calls, which the notebooks record in ``run_costs.csv``.

Assumed: large arrays are not changed in place between calls (their digest is remembered per
array object, for arrays marked read-only, as :meth:`garnet_lib.data.SplitCache.load` marks them).
"""
from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import inspect
import os
import pickle
import platform
import types
import weakref
from pathlib import Path

import numpy as np
import torch

from .utils import atomic_path, cache_root, update_digest

#: Modules whose source does not enter the key: they draw and write tables, they compute nothing scored.
PRESENTATION_MODULES = ("viz.py", "viz_unproject.py", "reports.py", "results.py", "progress.py", "testing.py")
#: Modules whose functions (and the objects of whose classes) :func:`digest` accepts by name: their
#: code is in the key through :func:`code_digest` or the library versions.
_KNOWN_MODULES = ("garnet_lib", "torch", "numpy", "math", "builtins", "functools", "operator")
_LARGE = 1 << 20  # arrays of at least this many bytes have their digest remembered (read-only ones)

_stats = {"hits": 0, "misses": 0, "uncached": 0}
_array_digests: dict = {}  # id(array) -> (weakref, digest)


class Uncacheable(TypeError):
    """An argument :func:`digest` cannot key by value."""


def enabled() -> bool:
    """False when ``$GARNET_EVAL_CACHE`` is ``0``, ``false``, ``no`` or ``off``."""
    return os.environ.get("GARNET_EVAL_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


def results_dir() -> Path:
    """``<cache>/results`` (:func:`garnet_lib.utils.cache_root`): one folder per kind of result."""
    return cache_root() / "results"


def stats() -> dict:
    """A copy of the counters since the process started (or :func:`reset_stats`): ``hits`` (read
    back), ``misses`` (computed and stored), ``uncached`` (computed, an argument not keyable or the
    cache off)."""
    return dict(_stats)


def reset_stats() -> None:
    for k in _stats:
        _stats[k] = 0


def code_text(source: str) -> str:
    """What of a module's source can change a result: its syntax tree without comments, layout and
    docstrings (``ast.dump``), so that editing a docstring keeps every cached result."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body \
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False)


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-1 over :func:`code_text` of every ``garnet_lib`` module except :data:`PRESENTATION_MODULES`
    (with their paths, sorted by path)."""
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(pkg).as_posix()
        if rel in PRESENTATION_MODULES:
            continue
        h.update(rel.encode() + b"\0" + code_text(path.read_text()).encode() + b"\0")
    return h.hexdigest()


def environment() -> dict:
    """What besides the code can change a result's last bits: library versions, the CPU kernels'
    capability, the thread count."""
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:  # older torch
        capability = "unknown"
    return {"torch": torch.__version__, "numpy": np.__version__, "machine": platform.machine(),
            "cpu_capability": capability, "threads": torch.get_num_threads()}


# ---------------------------------------------------------------------------------------------
# Digests
# ---------------------------------------------------------------------------------------------

def _array_bytes_digest(a: np.ndarray) -> str:
    h = hashlib.sha1()
    update_digest(h, a)
    return h.hexdigest()


def _array_digest(a: np.ndarray) -> str:
    if a.nbytes < _LARGE or a.flags.writeable:
        return _array_bytes_digest(a)
    hit = _array_digests.get(id(a))
    if hit is not None and hit[0]() is a:
        return hit[1]
    d = _array_bytes_digest(a)
    try:
        _array_digests[id(a)] = (weakref.ref(a), d)
    except TypeError:  # not weak-referenceable: not remembered
        pass
    return d


def _tensor_digest(t: torch.Tensor) -> str:
    t = t.detach()
    raw = t.cpu().contiguous().reshape(-1)
    if raw.dtype != torch.uint8 and raw.numel():
        raw = raw.view(torch.uint8)
    h = hashlib.sha1(f"{t.dtype}{tuple(t.shape)}{t.device.type}".encode())
    h.update(raw.numpy().data if raw.numel() else b"")
    return h.hexdigest()


def _known_module(name: str | None) -> bool:
    return bool(name) and name.split(".")[0] in _KNOWN_MODULES


def _feed(h, obj, seen: dict, depth: int = 0) -> None:
    """Update ``h`` with a digest of ``obj``'s value; raises :class:`Uncacheable`."""
    if depth > 40:
        raise Uncacheable("argument nested too deeply")
    put = h.update
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        put(f"{type(obj).__name__}:{obj!r};".encode())
        return
    if isinstance(obj, (np.generic, torch.dtype, torch.device)):
        put(f"{type(obj).__name__}:{obj!r};".encode())
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            put(b"objarray[")
            for x in obj.reshape(-1).tolist():
                _feed(h, x, seen, depth + 1)
            put(f"]{obj.shape};".encode())
            return
        put(b"ndarray:" + _array_digest(obj).encode() + b";")
        return
    if isinstance(obj, torch.Tensor):
        put(b"tensor:" + _tensor_digest(obj).encode() + b";")
        return
    if id(obj) in seen:  # a cycle or a shared object: its position of first appearance
        put(f"ref:{seen[id(obj)][0]};".encode())
        return
    seen[id(obj)] = (len(seen), obj)  # the object is held, so that its id is not reused during the digest
    if isinstance(obj, (list, tuple)):
        put(f"{type(obj).__name__}[{len(obj)}".encode())
        for x in obj:
            _feed(h, x, seen, depth + 1)
        put(b"]")
        return
    if isinstance(obj, dict):
        put(f"dict[{len(obj)}".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k, seen, depth + 1)
            _feed(h, obj[k], seen, depth + 1)
        put(b"]")
        return
    if isinstance(obj, (set, frozenset)):
        put(f"set[{len(obj)}".encode())
        for x in sorted(obj, key=repr):
            _feed(h, x, seen, depth + 1)
        put(b"]")
        return
    if isinstance(obj, np.random.Generator):
        put(b"rng:")
        _feed(h, obj.bit_generator.state, seen, depth + 1)
        return
    if isinstance(obj, torch.Generator):
        put(b"torchrng:")
        _feed(h, obj.get_state(), seen, depth + 1)
        return
    if isinstance(obj, torch.nn.Module):
        _feed_module(h, obj, seen, depth)
        return
    if isinstance(obj, types.MethodType):
        put(b"method:")
        _feed(h, obj.__func__, seen, depth + 1)
        _feed(h, obj.__self__, seen, depth + 1)
        return
    if isinstance(obj, functools.partial):
        put(b"partial:")
        _feed(h, (obj.func, obj.args, obj.keywords), seen, depth + 1)
        return
    if isinstance(obj, types.FunctionType):
        if not _known_module(obj.__module__):
            raise Uncacheable(f"function {obj.__qualname__} of {obj.__module__} (not the library's code)")
        put(f"function:{obj.__module__}.{obj.__qualname__};".encode())
        _feed(h, (obj.__defaults__, obj.__kwdefaults__), seen, depth + 1)
        _feed(h, tuple(c.cell_contents for c in obj.__closure__ or ()), seen, depth + 1)
        return
    if isinstance(obj, (types.BuiltinFunctionType, type)):
        if not _known_module(getattr(obj, "__module__", None)):
            raise Uncacheable(f"{obj!r} is not the library's, torch's or numpy's")
        put(f"name:{obj.__module__}.{obj.__qualname__};".encode())
        return
    cls = type(obj)
    if dataclasses.is_dataclass(obj):
        put(f"dataclass:{cls.__module__}.{cls.__qualname__}".encode())
        _feed(h, {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}, seen, depth + 1)
        return
    if cls.__module__.startswith("garnet_lib") and hasattr(obj, "__dict__"):
        put(f"object:{cls.__module__}.{cls.__qualname__}".encode())
        _feed(h, vars(obj), seen, depth + 1)
        return
    raise Uncacheable(f"cannot key an argument of type {cls.__module__}.{cls.__qualname__}")


def _feed_module(h, module: torch.nn.Module, seen: dict, depth: int) -> None:
    """A network: every parameter and buffer by value, and each submodule's class and settings
    (its public instance attributes other than ``training``, e.g. a replaced method)."""
    put = h.update
    put(f"module:{type(module).__module__}.{type(module).__qualname__}[".encode())
    for name, t in list(module.named_parameters(remove_duplicate=False)) + list(module.named_buffers(remove_duplicate=False)):
        put(name.encode() + b"=" + _tensor_digest(t).encode() + b";")
    for name, sub in module.named_modules(remove_duplicate=False):
        put(f"{name}:{type(sub).__module__}.{type(sub).__qualname__}".encode())
        plain = {k: v for k, v in vars(sub).items() if not k.startswith("_") and k != "training"}
        _feed(h, plain, seen, depth + 1)
    put(b"]")


def digest(*objs) -> str:
    """SHA-1 of the values of ``objs`` (see the module's docstring); raises :class:`Uncacheable`."""
    h = hashlib.sha1()
    seen: dict = {}
    for o in objs:
        _feed(h, o, seen)
    return h.hexdigest()


def call_key(fn, args: tuple, kwargs: dict, skip=()) -> str:
    """The key of ``fn(*args, **kwargs)``: its name, its arguments bound to its signature with their
    defaults (but those named in ``skip``), :func:`code_digest` and :func:`environment`; raises
    :class:`Uncacheable`."""
    bound = inspect.signature(fn).bind(*args, **kwargs)
    bound.apply_defaults()
    parts = {k: v for k, v in bound.arguments.items() if k not in skip}
    return digest(f"{fn.__module__}.{fn.__qualname__}", parts, code_digest(), environment())


# ---------------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------------

def memoize(kind: str, skip=()):
    """Decorate a deterministic scoring function so that its result is cached on disk under
    ``results_dir() / kind``. ``skip``: names of arguments that do not change the result (a
    progress flag) and stay out of the key. The function must not depend on global random state
    (pass a seed) nor mutate its arguments; its result must pickle."""
    if not kind or not isinstance(kind, str) or "/" in kind:
        raise ValueError(f"kind must be a non-empty name without '/', got {kind!r}")

    def wrap(fn):
        bad = [s for s in skip if s not in inspect.signature(fn).parameters]
        if bad:
            raise ValueError(f"memoize({kind!r}): {fn.__qualname__} has no arguments {bad}")

        @functools.wraps(fn)
        def cached(*args, **kwargs):
            if not enabled():
                _stats["uncached"] += 1
                return fn(*args, **kwargs)
            try:
                key = call_key(fn, args, kwargs, skip)
            except Uncacheable:
                _stats["uncached"] += 1
                return fn(*args, **kwargs)
            path = results_dir() / kind / f"{key}.pkl"
            if path.exists():
                try:
                    with open(path, "rb") as f:
                        out = pickle.load(f)
                    _stats["hits"] += 1
                    return out
                except Exception:  # unreadable (truncated by a crash, another pickle version): recompute
                    pass
            out = fn(*args, **kwargs)
            with atomic_path(path, suffix=".tmp") as tmp:
                with open(tmp, "wb") as f:
                    pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
            _stats["misses"] += 1
            return out

        cached.uncached = fn
        return cached

    return wrap


def summary() -> str:
    """``"N evaluations reused, M computed"`` (and the uncached count when any) for a run's details."""
    s = stats()
    text = f"{s['hits']} evaluations reused, {s['misses']} computed"
    return text + (f", {s['uncached']} uncached" if s["uncached"] else "")
