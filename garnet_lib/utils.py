"""Small shared helpers: seeding, paths, atomic writes, devices and mixed precision, Open3D."""
from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import os
import random
import re
import sys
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


#: The side studies of the recipe (``tools/studies.py``), run on the cpu profile and committed, whatever
#: profile a notebook runs: notebook 03 cites them.
STUDIES_DIR = REPO_ROOT / "figures" / "studies"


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


def update_digest(h, a: np.ndarray) -> None:
    """Feed one array's dtype, shape and bytes (C order, read in place, not copied) into the hash
    object ``h`` (a :mod:`hashlib` hash): the one definition of an array's digest, used by
    :func:`arrays_digest` (data identities) and :mod:`garnet_lib.evalcache` (evaluation keys)."""
    a = np.ascontiguousarray(a)
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    if a.size:
        h.update(a.reshape(-1).view(np.uint8).data)


def arrays_digest(arrays: dict) -> str:
    """sha256 over the names, dtypes, shapes and bytes of a dict of arrays (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        update_digest(h, arrays[k])
    return h.hexdigest()


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


#: ``ONEDNN_MAX_CPU_ISA`` values (oneDNN's names, upper case) that still allow native bf16
#: (AVX512-BF16 or AMX). Any other value caps oneDNN below them: its bf16 convolutions are then
#: emulated, as on a CPU without those instructions.
ONEDNN_BF16_ISAS = frozenset({
    "ALL", "DEFAULT", "AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX10_1_512", "AVX512_CORE_AMX",
    "AVX10_1_512_AMX", "AVX512_CORE_AMX_FP16", "AVX10_1_512_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2",
})


@functools.lru_cache(maxsize=8)
def cpu_bf16_flags(path: str = "/proc/cpuinfo") -> tuple[str, ...]:
    """The CPU's native bf16 instruction sets that ``path`` lists: a subset of ``("amx_bf16",
    "avx512_bf16")``, empty where the file is missing (not Linux). Read once per path: the
    precision choice asks at every training step."""
    try:
        with open(path) as f:
            flags = set(f.read().split())
    except OSError:
        return ()
    return tuple(f for f in ("amx_bf16", "avx512_bf16") if f in flags)


def cpu_isa_restrictions(environ=None) -> dict:
    """The switches of this process that make the CPU behave as one with fewer instructions, as a
    dict of the ones set: ``ONEDNN_MAX_CPU_ISA`` (oneDNN, hence every convolution),
    ``ATEN_CPU_CAPABILITY`` (ATen's element-wise kernels) and ``NPY_DISABLE_CPU_FEATURES`` (numpy).
    ``make unit-noamx`` sets all three to run the suite as on a CPU with AVX2 only."""
    environ = os.environ if environ is None else environ
    return {k: environ[k] for k in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "NPY_DISABLE_CPU_FEATURES")
            if environ.get(k)}


def bf16_supported(device: torch.device | str = "cpu", *, environ=None, cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True where bf16 autocast is fast: CUDA with bf16, or a CPU with AMX / AVX512-BF16
    (:func:`cpu_bf16_flags`) that this process may use. A CPU restriction of
    :func:`cpu_isa_restrictions` turns it off: ``ONEDNN_MAX_CPU_ISA`` below
    :data:`ONEDNN_BF16_ISAS`, or ATen's capability below AVX512 (``ATEN_CPU_CAPABILITY``, as
    ``torch.backends.cpu.get_cpu_capability()`` reports it). Elsewhere bf16 is emulated, many times
    slower than fp32, so every ``"auto"`` precision choice of the workbook runs fp32 there."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if not cpu_bf16_flags(cpuinfo):
        return False
    environ = os.environ if environ is None else environ
    isa = environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    if isa and isa not in ONEDNN_BF16_ISAS:
        return False
    # torch reads ATEN_CPU_CAPABILITY once, at start-up; an ``environ`` passed in (tests) may set it
    capability = environ.get("ATEN_CPU_CAPABILITY") or torch.backends.cpu.get_cpu_capability()
    return capability.strip().lower().startswith("avx512")


@functools.lru_cache(maxsize=1)
def cpu_bf16_small_conv_ok() -> bool:
    """True where oneDNN's bf16 3D convolution gives the right weight gradient when the kernel is
    at least as large as the input: a probe of one 3^3 convolution (8 to 8 channels, padding 1) on
    a 2^3 input, in bf16 and in fp32, run once per process (milliseconds).

    It is False on an AMD EPYC of family 26 (AVX512-BF16 without AMX) with torch 2.13's oneDNN
    3.12: there the bf16 weight gradient of such convolutions is unrelated to the fp32 one (relative
    error about 1, sometimes inf or NaN; the output and the input gradient are right), while every
    convolution with a kernel smaller than its input agrees to 0.3%. It is True on the AVX2 path
    (measured with ``ONEDNN_MAX_CPU_ISA=AVX2``). :class:`garnet_lib.models.unet.Conv3d` reads it. The probe runs with gradients on
    and autocast off, whatever the caller's context (``no_grad``, ``inference_mode``, autocast)."""
    import torch.nn.functional as F

    grads = []
    # the first call may come from anywhere: under no_grad, inference_mode or autocast
    with torch.inference_mode(False), torch.enable_grad(), torch.autocast("cpu", enabled=False):
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(4, 8, 2, 2, 2, generator=gen)
        w = torch.randn(8, 8, 3, 3, 3, generator=gen) * 0.1
        g = torch.randn(4, 8, 2, 2, 2, generator=gen)
        for dt in (torch.bfloat16, torch.float32):
            for cl in (torch.contiguous_format, torch.channels_last_3d):
                ww = w.to(dt).contiguous(memory_format=cl).detach().requires_grad_()
                F.conv3d(x.to(dt).contiguous(memory_format=cl), ww, None, padding=1).backward(g.to(dt))
                grads.append(ww.grad.float())
    ref = grads[-1]
    return all(bool(torch.isfinite(d).all()) and float((d - ref).norm() / ref.norm()) < 0.05 for d in grads[:2])


def cpu_kind() -> str:
    """One word-like label of the CPU path this process computes on, for run records:
    ATen's capability (``AVX2``, ``AVX512``, ...), ``+bf16`` where :func:`bf16_supported`, and
    ``restricted`` where a switch of :func:`cpu_isa_restrictions` is set; e.g. ``AVX512+bf16``,
    ``AVX2``, ``AVX2 restricted``."""
    label = torch.backends.cpu.get_cpu_capability() + ("+bf16" if bf16_supported("cpu") else "")
    return label + (" restricted" if cpu_isa_restrictions() else "")


#: The files whose state is the workbook's code, for :func:`code_commit` (not the executed
#: ``.ipynb``, the figures or the caches a run itself writes).
CODE_PATHS = ("garnet_lib", "tools", "notebooks/*.py", "Makefile", "environment.txt", "pyproject.toml")


def code_commit() -> str:
    """The commit of the code this process runs, for run records: ``git rev-parse --short=12 HEAD``
    of the repository, with ``+dirty`` when a file of :data:`CODE_PATHS` differs from it (an
    uncommitted change); ``""`` outside a git checkout (a copied tree, no ``git``)."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=20)
        if head.returncode != 0:
            return ""
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no", "--",
                                *CODE_PATHS], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return ""
    return head.stdout.strip() + ("+dirty" if dirty.returncode != 0 or dirty.stdout.strip() else "")


def autocast(device: torch.device | str, mode: str = "auto"):
    """bf16 autocast context where supported (``mode="auto"``), else a no-op (``"off"`` forces fp32)."""
    device = torch.device(device)
    if mode not in ("auto", "off", "bf16"):
        raise ValueError(f"amp mode {mode!r}; allowed: auto, off, bf16")
    if mode == "off" or (mode == "auto" and not bf16_supported(device)):
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


# ---------------------------------------------------------------------------------------------
# Open3D: one lazy, quiet import for the whole package
# ---------------------------------------------------------------------------------------------

_OPEN3D = None  # the module, once imported

#: What ``import open3d`` prints inside a Jupyter kernel (open3d/__init__.py enables its WebRTC
#: visualizer there): informational only, so :func:`import_open3d` drops exactly these lines.
OPEN3D_BANNER = frozenset({
    "Jupyter environment detected. Enabling Open3D WebVisualizer.",
    "[Open3D INFO] WebRTC GUI backend enabled.",
    "[Open3D INFO] WebRTCWindowSystem: HTTP handshake server disabled.",
})
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _replay_without_banner(text: str, stream) -> None:
    """Write ``text`` to ``stream`` minus the lines of :data:`OPEN3D_BANNER`."""
    kept = [line for line in text.splitlines(keepends=True)
            if _ANSI.sub("", line).strip() not in OPEN3D_BANNER]
    if kept:
        stream.write("".join(kept))
        stream.flush()


def import_open3d():
    """``open3d``, imported once (module-level cache), quietly and with a clear error.

    - Missing Debian libraries (``OSError`` from the shared library) give an ``ImportError`` that
      says what to install.
    - Inside a Jupyter kernel ``import open3d`` prints a banner ("Jupyter environment detected.
      Enabling Open3D WebVisualizer." and two ``[Open3D INFO] WebRTC...`` lines, all through
      Python's ``sys.stdout``). Everything the import writes to ``sys.stdout``/``sys.stderr`` is
      captured and written back afterwards *without those lines*: warnings and anything else
      still reach the user. The WebVisualizer itself is still enabled as Open3D intends.
    If ``open3d`` was already imported elsewhere this just returns it (nothing is printed again).
    """
    global _OPEN3D
    if _OPEN3D is None:
        out, err = io.StringIO(), io.StringIO()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                import open3d
        except OSError as e:  # pragma: no cover - depends on the machine
            raise ImportError(
                f"import open3d failed ({e}); it needs Debian's libusb-1.0-0 and libgomp1: "
                "run `make env` (or apt-get install libusb-1.0-0 libgomp1)"
            ) from e
        finally:
            _replay_without_banner(out.getvalue(), sys.stdout)
            _replay_without_banner(err.getvalue(), sys.stderr)
        _OPEN3D = open3d
    return _OPEN3D


def to_o3d_mesh(mesh):
    """A trimesh.Trimesh as an ``open3d.t.geometry.TriangleMesh`` (float32 / int32)."""
    o3d = import_open3d()
    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32))
    t.triangle.indices = o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.int32))
    return t
