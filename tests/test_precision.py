"""The workbook's precision choice (``garnet_lib.utils.bf16_supported``) follows the CPU and the
switches that restrict it, so that ``make unit-noamx`` on an AMX machine runs as an AVX2 machine would."""
import os
import subprocess
import sys

import pytest
import torch

from garnet_lib.utils import autocast, bf16_supported, cpu_bf16_flags, cpu_isa_restrictions, cpu_kind


@pytest.fixture
def amx_cpuinfo(tmp_path):
    """A ``/proc/cpuinfo`` of a CPU with AMX (the flags line of a Sapphire Rapids core)."""
    p = tmp_path / "cpuinfo_amx"
    p.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw avx512_bf16 amx_bf16 amx_tile amx_int8\n")
    return str(p)


@pytest.fixture
def avx2_cpuinfo(tmp_path):
    p = tmp_path / "cpuinfo_avx2"
    p.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma sha_ni vaes\n")
    return str(p)


def test_cpuinfo_flags_are_read_as_words(amx_cpuinfo, avx2_cpuinfo, tmp_path):
    assert cpu_bf16_flags(amx_cpuinfo) == ("amx_bf16", "avx512_bf16")
    assert cpu_bf16_flags(avx2_cpuinfo) == ()
    assert cpu_bf16_flags(str(tmp_path / "missing")) == ()
    lookalike = tmp_path / "lookalike"
    lookalike.write_text("flags\t: xamx_bf16y\n")  # a substring is not a flag
    assert cpu_bf16_flags(str(lookalike)) == ()


def test_bf16_follows_the_cpu_and_every_restriction(amx_cpuinfo, avx2_cpuinfo):
    full = {"ATEN_CPU_CAPABILITY": "avx512"}  # as ATen reports itself on an AMX machine
    assert bf16_supported("cpu", environ=full, cpuinfo=amx_cpuinfo)
    assert not bf16_supported("cpu", environ=full, cpuinfo=avx2_cpuinfo)
    for isa in ("AVX2", "avx2", "AVX512_CORE", "AVX512_CORE_VNNI", "SSE41"):  # below native bf16
        assert not bf16_supported("cpu", environ={**full, "ONEDNN_MAX_CPU_ISA": isa}, cpuinfo=amx_cpuinfo), isa
    for isa in ("AVX512_CORE_BF16", "AVX512_CORE_AMX", "ALL"):
        assert bf16_supported("cpu", environ={**full, "ONEDNN_MAX_CPU_ISA": isa}, cpuinfo=amx_cpuinfo), isa
    for cap in ("avx2", "default"):
        assert not bf16_supported("cpu", environ={"ATEN_CPU_CAPABILITY": cap}, cpuinfo=amx_cpuinfo), cap


def test_restrictions_name_the_switches_that_are_set():
    env = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "", "PATH": "/bin", "NPY_DISABLE_CPU_FEATURES": "X86_V4"}
    assert cpu_isa_restrictions(env) == {"ONEDNN_MAX_CPU_ISA": "AVX2", "NPY_DISABLE_CPU_FEATURES": "X86_V4"}
    assert cpu_isa_restrictions({}) == {}


def test_auto_precision_is_fp32_where_bf16_is_not_native():
    ctx = autocast("cpu", "auto")
    if bf16_supported("cpu"):
        assert isinstance(ctx, torch.autocast)
    else:
        with ctx:
            assert not torch.is_autocast_enabled("cpu")
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_a_restricted_process_chooses_fp32_and_says_so():
    """A real child process under ``make unit-noamx``'s switches: ATen runs AVX2 kernels at most,
    the workbook picks fp32, and the run records say the CPU was restricted."""
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    code = ("import torch; from garnet_lib.utils import bf16_supported, cpu_kind; "
            "print(torch.backends.cpu.get_cpu_capability(), bf16_supported('cpu'), cpu_kind())")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out[0] in ("AVX2", "DEFAULT") and out[1] == "False" and out[-1] == "restricted", out
    assert cpu_kind().startswith(torch.backends.cpu.get_cpu_capability())
