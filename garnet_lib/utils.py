"""Small shared helpers: seeding, paths, atomic writes, devices and mixed precision."""
from __future__ import annotations

import contextlib
import hashlib
import os
import random
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, numpy's global state and torch (CPU and CUDA) together."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


def cache_root() -> Path:
    """Where generated data and checkpoints live: ``$GARNET_CACHE`` or ``<repo>/.cache`` (git-ignored)."""
    return Path(os.environ.get("GARNET_CACHE", REPO_ROOT / ".cache"))


def figures_dir() -> Path:
    """``$GARNET_FIGURES`` or ``<repo>/figures``; created if missing."""
    d = Path(os.environ.get("GARNET_FIGURES", REPO_ROOT / "figures"))
    d.mkdir(parents=True, exist_ok=True)
    return d


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path next to ``path``; on success it is renamed onto ``path``.

    If the block raises (or the process dies), ``path`` is left untouched and the temporary file
    is removed (or left with a ``.tmp`` name that no reader looks for).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=suffix or ".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def arrays_digest(arrays: dict) -> str:
    """sha256 over the names, dtypes, shapes and bytes of a dict of arrays (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """True where bf16 autocast is fast: CUDA with bf16, or a CPU with AMX / AVX512-BF16."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return ("amx_bf16" in flags) or ("avx512_bf16" in flags)


def autocast(device: torch.device | str, mode: str = "auto"):
    """bf16 autocast context where supported (``mode="auto"``), else a no-op (``"off"`` forces fp32)."""
    device = torch.device(device)
    if mode not in ("auto", "off", "bf16"):
        raise ValueError(f"amp mode {mode!r}; allowed: auto, off, bf16")
    if mode == "off" or (mode == "auto" and not bf16_supported(device)):
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)
