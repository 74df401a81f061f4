"""learn.precision resolution (dpnlab.seeds.precision): fp32 | bf16 | auto by device and CPU flags."""

from __future__ import annotations

import pytest
import torch

from dpnlab.errors import ConfigError
from dpnlab.seeds import precision

CPU = torch.device("cpu")
CUDA = torch.device("cuda")


@pytest.fixture
def flags(monkeypatch):
    """Set the CPU flags the module reads (as from /proc/cpuinfo)."""
    def set_flags(*names: str) -> None:
        monkeypatch.setattr(precision, "cpu_flags", lambda: set(names) | {"fpu", "sse2"})
    return set_flags


@pytest.fixture
def cuda(monkeypatch):
    def set_cuda(available: bool, bf16: bool) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: available)
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: bf16)
    return set_cuda


@pytest.mark.parametrize("cpu_flags", [("avx2", "avx512f", "amx_bf16", "amx_tile"), ("avx2", "avx512f", "avx512_bf16"),
                                       ("avx2", "avx512f"), ("avx2", "fma")])
def test_auto_on_cpu_is_fp32_whatever_the_flags(flags, cpu_flags):
    """Measured on the AMX-BF16 CPU here (runs/bench/stacked.json, Table-1 shape, 1 thread):
    bf16 autocast ran at 0.45-0.59x fp32's samples/s, so auto never picks it on a CPU."""
    flags(*cpu_flags)
    assert precision.resolve_precision("auto", CPU) == "fp32"


def test_fp32_is_fp32_everywhere(flags, cuda):
    flags("amx_bf16")
    cuda(True, True)
    assert precision.resolve_precision("fp32", CPU) == "fp32"
    assert precision.resolve_precision("fp32", CUDA) == "fp32"


def test_bf16_on_a_cpu_with_amx_is_bf16(flags):
    flags("amx_bf16")
    assert precision.resolve_precision("bf16", CPU) == "bf16"


def test_bf16_on_a_cpu_without_it_is_a_one_line_config_error(flags):
    flags("avx2", "avx512f")
    with pytest.raises(ConfigError) as err:
        precision.resolve_precision("bf16", CPU)
    msg = str(err.value)
    assert msg.startswith("learn.precision: bf16 needs ") and "AMX-BF16" in msg and "\n" not in msg


@pytest.mark.parametrize("available, bf16, expected", [(True, True, "bf16"), (True, False, "fp32"),
                                                       (False, False, "fp32")])
def test_auto_on_cuda_follows_is_bf16_supported(cuda, flags, available, bf16, expected):
    flags("amx_bf16")          # the host CPU does not matter for a CUDA device
    cuda(available, bf16)
    assert precision.resolve_precision("auto", CUDA) == expected
    if expected == "bf16":
        assert precision.resolve_precision("bf16", CUDA) == "bf16"
    else:
        with pytest.raises(ConfigError, match=r"^learn.precision: bf16 needs a CUDA GPU"):
            precision.resolve_precision("bf16", CUDA)


def test_other_devices_are_fp32_under_auto_and_refuse_bf16(flags):
    flags("amx_bf16")
    mps = torch.device("mps")
    assert precision.resolve_precision("auto", mps) == "fp32"
    with pytest.raises(ConfigError, match="^learn.precision: bf16 needs"):
        precision.resolve_precision("bf16", mps)


def test_unknown_name_is_a_config_error():
    with pytest.raises(ConfigError, match="^learn.precision: must be one of fp32, bf16, auto"):
        precision.resolve_precision("fp16", CPU)


def test_without_proc_cpuinfo_torch_capability_decides_if_bf16_is_allowed(monkeypatch):
    monkeypatch.setattr(precision, "cpu_flags", lambda: set())
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    with pytest.raises(ConfigError, match="^learn.precision: bf16 needs"):
        precision.resolve_precision("bf16", CPU)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512_BF16")
    assert precision.resolve_precision("bf16", CPU) == "bf16"


def test_this_machine_reads_real_flags():
    """No monkeypatching: bf16 is allowed exactly where the flags say so; auto stays fp32 on a CPU."""
    assert precision.resolve_precision("auto", CPU) == "fp32"
    if precision.cpu_has_bf16():
        assert precision.resolve_precision("bf16", CPU) == "bf16"
    else:
        with pytest.raises(ConfigError):
            precision.resolve_precision("bf16", CPU)


@pytest.mark.parametrize("name, device, prec, expected", [
    ("auto", "cpu", "fp32", "off"), ("auto", "cpu", "bf16", "grouped"), ("auto", "cuda", "fp32", "vmap"),
    ("vmap", "cpu", "fp32", "vmap"), ("grouped", "cpu", "bf16", "grouped"), ("off", "cpu", "fp32", "off")])
def test_stack_resolution(name, device, prec, expected):
    assert precision.resolve_stack(name, torch.device(device), prec) == expected


def test_stack_off_with_bf16_is_a_config_error():
    with pytest.raises(ConfigError, match="^learn.stack: off leaves no stacked pass"):
        precision.resolve_stack("off", CPU, "bf16")


# ---------------------------------------------------------------------------------- flush_denormal
_FLUSH_PROBE = r"""
import sys, threading, torch
from dpnlab.config import compose
from dpnlab.seed_run import Run
from pathlib import Path
cfg = compose(["experiment=smoke", "threads=2", f"flush_denormal={sys.argv[1]}", "tracking.uri=sqlite:///x.db"])
run = Run(cfg, Path("r"))
x = torch.full((1 << 22,), 1e-39)       # 4 M denormals: every OpenMP thread computes a share of x * 1
out = {"main": int((x * 1.0).count_nonzero())}
def seed_thread():                       # a seed thread (dpnlab.seeds.threads) is started after the Run
    torch.set_num_threads(1)
    out["thread"] = int((x * 1.0).count_nonzero())
t = threading.Thread(target=seed_thread); t.start(); t.join()
print(out["main"], out["thread"], torch.get_num_threads())
"""


@pytest.mark.parametrize("flush, nonzero", [("true", 0), ("false", 1 << 22)])
def test_a_run_flushes_denormals_on_every_thread_it_computes_on(tmp_path, flush, nonzero):
    """FTZ/DAZ is a per-thread CPU flag: the Run sets it before torch starts OpenMP's pool, so
    the pool's threads and the seed threads started later inherit it (x * 1 on 4 M denormals
    gives 0 everywhere); ``flush_denormal=false`` leaves IEEE arithmetic as it is. In a
    subprocess: the flag would outlive the test in pytest's threads."""
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", _FLUSH_PROBE, flush], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120, env={**__import__("os").environ, "OMP_NUM_THREADS": "2"})
    assert p.returncode == 0, p.stderr[-2000:]
    main, thread, threads = map(int, p.stdout.split()[-3:])
    assert (main, thread, threads) == (nonzero, nonzero, 2)
