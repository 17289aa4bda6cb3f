"""Evaluation results kept on disk, keyed by what determines them.

A notebook re-executed with its checkpoints cached still spends most of its time scoring the same
networks on the same test sequences (notebook 05's exhaustive view search alone is about 7 minutes
on the cpu profile). :func:`memoize` wraps such a scoring function: its result is stored as
``<cache>/results/v<EVAL_VERSION>-<environment hash>/<kind>/<key>.pkl`` (:func:`entry_path`), and a
later call whose key matches reads it back instead of computing. The key is a SHA-1 over

- the function's module and name;
- every argument, bound to the function's signature with its defaults, but those named in
  ``skip`` (:func:`digest`): a network by its class (and the class's ``version`` attribute, the
  one :func:`garnet_lib.models.model_version` reads), every parameter and buffer (dtype, shape,
  device, bytes) and the plain settings of each of its submodules (including any method replaced
  on an instance, e.g. :func:`garnet_lib.evaluation.true_inputs`): the checkpoint's identity; a data
  set by its arrays and settings (walk seeds, noise): the data's identity; numbers, strings,
  arrays, dataclasses and the library's own objects by value; a function of ``garnet_lib``, torch,
  numpy or the standard library by its name;
- :data:`EVAL_VERSION`, the version of what the cached functions compute from those arguments;
- :func:`environment`: the versions of every library that computes (:data:`LIBRARIES`: torch,
  numpy, scikit-learn's k-means, scipy's assignment, Open3D's ray casting) and of Python, the
  CPU path (:func:`garnet_lib.utils.cpu_kind`: the kernels' instruction set, bf16 autocast),
  torch's thread count and CUDA build and, once CUDA is in use, the GPUs (each can change the
  last bits of a float sum, or the precision a default ``amp="auto"`` runs in).

The library's own code is not in the key, so a refactor keeps every result. **Bump**
:data:`EVAL_VERSION` whenever a change makes a cached function return something else for the same
arguments: the evaluation code, the metrics, the segmentation and matching, a model's forward pass
(a network is keyed by its weights, not its code), a default setting read inside. The golden test
``tests/test_golden_eval.py`` recomputes the ``score``, ``depth_quality``, ``segmentation`` and
``amodal`` evaluations on fixed inputs and fails, naming the constant, when their results move
without a bump; the policies' (``oneway``, ``policies``) have no such guard. Every read of the version and the
environment happens at call time: a kernel that reloads this module (or sets the constant) gets
the new keys at once.

Eviction: the results of other versions and environments are in other folders.
:func:`prune_stale` deletes the folders no current key can reach: those of an earlier
:data:`EVAL_VERSION` and, of the current version, those of an environment not used for
:data:`STALE_ENVIRONMENT_DAYS` days (another thread count may be a concurrent run), together with
anything else in :func:`results_dir` that is not a key folder, and temporary files left by a
crashed write. It runs
once per process, cache folder and key folder, at the first write, and never deletes an entry of
the running version and environment. :func:`evict` runs it and, given ``keep_bytes``, also deletes
the least recently used entries (a hit refreshes an entry's modification time) until the entries
hold at most that many bytes.

An argument :func:`digest` does not know (a notebook's own function, an open file, a generator of
unknown state) makes that call run uncached, never share a key. Set ``GARNET_EVAL_CACHE=0`` to turn
the cache off. Entries are written to a temporary file and renamed (:func:`garnet_lib.utils.atomic_path`);
an unreadable entry is computed again and rewritten. :func:`stats` counts hits, misses and uncached
calls, which the notebooks record in ``run_costs.csv``.

Assumed: large arrays are not changed in place between calls (their digest is remembered per
array object, for arrays marked read-only, as :meth:`garnet_lib.data.SplitCache.load` marks them).
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import inspect
import json
import os
import pickle
import platform
import re
import shutil
import sys
import time
import types
import weakref
from pathlib import Path

import numpy as np
import torch

from .utils import atomic_path, cache_root, cpu_kind, update_digest

#: The version of what the cached functions return for given arguments. Bump it (and record the
#: golden results again: ``python tests/test_golden_eval.py --record``) whenever a change makes any
#: of them return something else for the same arguments; see the module's docstring.
EVAL_VERSION = 2  # 2: the policies' evaluations (visited views masked, oneway horizontal or vertical, open-loop)
#: The libraries whose code computes cached results: ``(name, module, distributions)``. The version
#: is the imported module's ``__version__`` when it is imported, else that of the first installed
#: distribution of the list (read from its metadata, without importing it); ``None`` when absent.
LIBRARIES = (("torch", "torch", ("torch",)), ("numpy", "numpy", ("numpy",)),
             ("scikit-learn", "sklearn", ("scikit-learn",)), ("scipy", "scipy", ("scipy",)),
             ("open3d", "open3d", ("open3d", "open3d-cpu")))
#: A key folder of the current version but another environment is deleted once unused this long.
STALE_ENVIRONMENT_DAYS = 7
#: A temporary file of a write older than this (seconds) is left by a crashed process: deleted.
STALE_TEMPORARY_S = 3600
#: Modules whose functions (and the objects of whose classes) :func:`digest` accepts by name: the
#: library's code is covered by :data:`EVAL_VERSION`, the others' by the versions of :func:`environment`.
_KNOWN_MODULES = ("garnet_lib", "torch", "numpy", "math", "builtins", "functools", "operator")
_LARGE = 1 << 20  # arrays of at least this many bytes have their digest remembered (read-only ones)
_VERSION_DIR = re.compile(r"v(\d+)-[0-9a-f]{12}")

_stats = {"hits": 0, "misses": 0, "uncached": 0}
_array_digests: dict = {}  # id(array) -> (weakref, digest)
_pruned: set = set()  # (results folder, key folder name) pruned by this process


class Uncacheable(TypeError):
    """An argument :func:`digest` cannot key by value."""


def enabled() -> bool:
    """False when ``$GARNET_EVAL_CACHE`` is ``0``, ``false``, ``no`` or ``off``."""
    return os.environ.get("GARNET_EVAL_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


def stats() -> dict:
    """A copy of the counters since the process started (or :func:`reset_stats`): ``hits`` (read
    back), ``misses`` (computed and stored), ``uncached`` (computed, an argument not keyable or the
    cache off)."""
    return dict(_stats)


def reset_stats() -> None:
    """Set every counter of :func:`stats` to 0."""
    for k in _stats:
        _stats[k] = 0


# ---------------------------------------------------------------------------------------------
# What the key holds besides the arguments
# ---------------------------------------------------------------------------------------------

def library_version(module: str, distributions=()) -> str | None:
    """The version of the library imported as ``module``: its ``__version__`` when it is imported,
    else that of the first of ``distributions`` installed (package metadata; the module is not
    imported); ``None`` when neither."""
    mod = sys.modules.get(module)
    version = getattr(mod, "__version__", None) if mod is not None else None
    if isinstance(version, str):
        return version
    for dist in distributions:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return None


def environment() -> dict:
    """What besides the arguments and :data:`EVAL_VERSION` can change a result, read now:
    ``{name: version}`` of :data:`LIBRARIES` and ``python``, ``machine``, ``cpu``
    (:func:`garnet_lib.utils.cpu_kind`), ``threads`` (torch's), ``cuda`` (torch's CUDA build, ``None``
    for a CPU build) and ``gpus`` (device names once CUDA is initialized, else ``None``)."""
    env = {name: library_version(module, dists) for name, module, dists in LIBRARIES}
    gpus = None
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        gpus = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    env.update(python=platform.python_version(), machine=platform.machine(), cpu=cpu_kind(),
               threads=torch.get_num_threads(), cuda=torch.version.cuda, gpus=gpus)
    return env


def environment_hash(env: dict | None = None) -> str:
    """12 hex digits of the SHA-1 of ``env`` (default: :func:`environment`), as JSON with sorted keys."""
    env = environment() if env is None else env
    return hashlib.sha1(json.dumps(env, sort_keys=True).encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------------------------
# Where entries are
# ---------------------------------------------------------------------------------------------

def results_dir() -> Path:
    """``<cache>/results`` (:func:`garnet_lib.utils.cache_root`): one folder per version and
    environment (:func:`key_dir`). It belongs to this module: :func:`prune_stale` deletes anything
    in it that no current key can reach."""
    return cache_root() / "results"


def key_dir(version: int | None = None, env: dict | None = None) -> Path:
    """``results_dir() / "v<version>-<environment_hash(env)>"``: the entries of one
    :data:`EVAL_VERSION` (default: the current one) and environment (default: this process's),
    one folder per kind inside, and ``environment.json`` saying which environment it is."""
    version = EVAL_VERSION if version is None else version
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise ValueError(f"EVAL_VERSION must be a non-negative int, got {version!r}")
    return results_dir() / f"v{version}-{environment_hash(env)}"


def entry_path(kind: str, key: str, version: int | None = None, env: dict | None = None) -> Path:
    """``key_dir(version, env) / kind / "<key>.pkl"``: where the result of a call of key ``key``
    (:func:`call_key`) is stored."""
    return key_dir(version, env) / kind / f"{key}.pkl"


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
    """A network: every parameter and buffer by value, and each submodule's class (with the
    class's ``version`` attribute, where it has one) and settings (its public instance attributes
    other than ``training``, e.g. a replaced method)."""
    put = h.update
    put(f"module:{type(module).__module__}.{type(module).__qualname__}[".encode())
    for name, t in list(module.named_parameters(remove_duplicate=False)) + list(module.named_buffers(remove_duplicate=False)):
        put(name.encode() + b"=" + _tensor_digest(t).encode() + b";")
    for name, sub in module.named_modules(remove_duplicate=False):
        cls = type(sub)
        put(f"{name}:{cls.__module__}.{cls.__qualname__}:{getattr(cls, 'version', None)!r}".encode())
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


def call_key(fn, args: tuple, kwargs: dict, skip=(), version: int | None = None, env: dict | None = None) -> str:
    """The key of ``fn(*args, **kwargs)``: its module and name, its arguments bound to its signature
    with their defaults (but those named in ``skip``), ``version`` (default: :data:`EVAL_VERSION`,
    read now) and ``env`` (default: :func:`environment`, read now); raises :class:`Uncacheable`."""
    bound = inspect.signature(fn).bind(*args, **kwargs)
    bound.apply_defaults()
    parts = {k: v for k, v in bound.arguments.items() if k not in skip}
    version = EVAL_VERSION if version is None else version
    env = environment() if env is None else env
    return digest(f"{fn.__module__}.{fn.__qualname__}", parts, {"EVAL_VERSION": version}, env)


# ---------------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------------

def _touch(*paths) -> None:
    """Set the modification time of ``paths`` to now (what :func:`evict` and :func:`prune_stale`
    read as the last use); a read-only cache is not an error."""
    for p in paths:
        try:
            os.utime(p)
        except OSError:
            pass


def _write_environment(folder: Path, version: int, env: dict) -> None:
    """``folder / "environment.json"``: the version and environment of a key folder, for people."""
    path = folder / "environment.json"
    if not path.exists():
        with atomic_path(path, suffix=".tmp") as tmp:
            tmp.write_text(json.dumps({"EVAL_VERSION": version, **env}, indent=1, sort_keys=True) + "\n")


def memoize(kind: str, skip=()):
    """Decorate a deterministic scoring function so that its result is cached on disk under
    ``key_dir() / kind``. ``skip``: names of arguments that do not change the result (a
    progress flag) and stay out of the key. The function must not depend on global random state
    (pass a seed) nor mutate its arguments; its result must pickle. Its undecorated self is
    ``.uncached``."""
    if not kind or not isinstance(kind, str) or "/" in kind or kind.startswith("."):
        raise ValueError(f"kind must be a non-empty name without '/' or a leading '.', got {kind!r}")

    def wrap(fn):
        bad = [s for s in skip if s not in inspect.signature(fn).parameters]
        if bad:
            raise ValueError(f"memoize({kind!r}): {fn.__qualname__} has no arguments {bad}")

        @functools.wraps(fn)
        def cached(*args, **kwargs):
            if not enabled():
                _stats["uncached"] += 1
                return fn(*args, **kwargs)
            version, env = EVAL_VERSION, environment()  # read at every call: a reload is seen
            try:
                key = call_key(fn, args, kwargs, skip, version=version, env=env)
            except Uncacheable:
                _stats["uncached"] += 1
                return fn(*args, **kwargs)
            path = entry_path(kind, key, version, env)
            if path.exists():
                try:
                    with open(path, "rb") as f:
                        out = pickle.load(f)
                    _stats["hits"] += 1
                    _touch(path, path.parents[1])
                    return out
                except Exception:  # unreadable (truncated by a crash, another pickle version): recompute
                    pass
            out = fn(*args, **kwargs)
            with atomic_path(path, suffix=".tmp") as tmp:
                with open(tmp, "wb") as f:
                    pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
            _stats["misses"] += 1
            folder = path.parents[1]
            _touch(folder)
            if (str(results_dir()), folder.name) not in _pruned:
                _write_environment(folder, version, env)
                prune_stale(folder)
            return out

        cached.uncached = fn
        return cached

    return wrap


def _size(path: Path) -> int:
    """Bytes of a file, or of every file under a folder."""
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        return path.stat().st_size
    except OSError:  # removed meanwhile by another process
        return 0


def _remove(path: Path) -> int:
    """Delete a file or a folder (one another process deletes too is not an error): bytes freed."""
    size = _size(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass
    return size


def prune_stale(current: Path | None = None, now: float | None = None) -> dict:
    """Delete what in :func:`results_dir` no current key can reach; keep ``current`` (default:
    :func:`key_dir`, this process's version and environment).

    Deleted: the key folders of an earlier version than ``current``'s; those of its version
    whose last use (the folder's modification time, refreshed by every hit and write) is more than
    :data:`STALE_ENVIRONMENT_DAYS` days before ``now`` (seconds since the epoch; default: now);
    anything else that is not a key folder (a file, a folder of another name); temporary
    files of a write older than :data:`STALE_TEMPORARY_S` in ``current``. Kept: ``current``'s
    entries and the folders of a later version (written by newer code, which prunes them itself).
    Returns ``{"removed": [names], "freed_bytes": int}``.
    """
    root = results_dir()
    current = key_dir() if current is None else Path(current)
    named = _VERSION_DIR.fullmatch(current.name)
    running = int(named.group(1)) if named else EVAL_VERSION
    now = time.time() if now is None else now
    _pruned.add((str(root), current.name))
    removed, freed = [], 0
    if not root.is_dir():
        return {"removed": removed, "freed_bytes": freed}
    for child in sorted(root.iterdir()):
        if child.name == current.name:
            continue
        m = _VERSION_DIR.fullmatch(child.name) if child.is_dir() else None
        if m is not None:
            version = int(m.group(1))
            if version > running:
                continue
            try:
                idle = now - child.stat().st_mtime
            except FileNotFoundError:
                continue
            if version == running and idle <= STALE_ENVIRONMENT_DAYS * 86400:
                continue
        freed += _remove(child)
        removed.append(child.name)
    if current.is_dir():
        for tmp in current.glob("*/*.tmp"):
            try:
                old = now - tmp.stat().st_mtime > STALE_TEMPORARY_S
            except FileNotFoundError:
                continue
            if old:
                freed += _remove(tmp)
                removed.append(f"{current.name}/{tmp.parent.name}/{tmp.name}")
    return {"removed": removed, "freed_bytes": freed}


def evict(keep_bytes: int | None = None) -> dict:
    """:func:`prune_stale`, then, when ``keep_bytes`` is given, delete the least recently used
    entries (oldest modification time first; a hit refreshes it) of every key folder left until
    the entries hold at most ``keep_bytes`` bytes (0: every entry).

    Returns ``{"removed": [names of folders and files], "freed_bytes": int, "kept_bytes": int
    (the entries' bytes left), "kept_entries": int}``.
    """
    if keep_bytes is not None and (isinstance(keep_bytes, bool) or not isinstance(keep_bytes, (int, np.integer))
                                   or keep_bytes < 0):
        raise ValueError(f"keep_bytes must be None or a non-negative int, got {keep_bytes!r}")
    out = prune_stale()
    entries = []
    root = results_dir()
    if root.is_dir():
        for p in root.glob("v*/*/*.pkl"):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            entries.append((st.st_mtime, st.st_size, p))
    entries.sort(key=lambda e: (e[0], str(e[2])))
    total = sum(size for _, size, _ in entries)
    kept = len(entries)
    if keep_bytes is not None:
        for _, size, p in entries:
            if total <= keep_bytes:
                break
            out["freed_bytes"] += _remove(p)
            out["removed"].append(str(p.relative_to(root)))
            total -= size
            kept -= 1
    out.update(kept_bytes=total, kept_entries=kept)
    return out


def summary() -> str:
    """``"N evaluations reused, M computed"`` (and the uncached count when any) for a run's details."""
    s = stats()
    text = f"{s['hits']} evaluations reused, {s['misses']} computed"
    return text + (f", {s['uncached']} uncached" if s["uncached"] else "")
