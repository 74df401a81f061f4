"""learn.precision resolution (dpnlab.precision): fp32 | bf16 | auto by device and CPU flags."""

from __future__ import annotations

import pytest
import torch

from dpnlab import precision
from dpnlab.config import ConfigError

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
