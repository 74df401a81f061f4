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


@pytest.mark.parametrize("cpu_flags, expected", [
    (("avx2", "avx512f", "amx_bf16", "amx_tile"), "bf16"),
    (("avx2", "avx512f", "avx512_bf16"), "bf16"),
    (("avx2", "avx512f"), "fp32"),
    (("avx2", "fma"), "fp32"),
])
def test_auto_on_cpu_follows_the_bf16_flags(flags, cpu_flags, expected):
    flags(*cpu_flags)
    assert precision.resolve_precision("auto", CPU) == expected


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


def test_without_proc_cpuinfo_torch_capability_decides(monkeypatch):
    monkeypatch.setattr(precision, "cpu_flags", lambda: set())
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert precision.resolve_precision("auto", CPU) == "fp32"
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512_BF16")
    assert precision.resolve_precision("auto", CPU) == "bf16"


def test_this_machine_reads_real_flags():
    """No monkeypatching: whatever this CPU is, auto gives one of the two and agrees with the flags."""
    got = precision.resolve_precision("auto", CPU)
    assert got == ("bf16" if precision.cpu_has_bf16() else "fp32")
