"""``learn.precision`` (fp32, bf16 or auto), ``learn.stack`` and ``learn.parallel_seeds``: how the updates run.

What was measured (docs/performance.md; a Sapphire-Rapids-class Xeon with
AMX-BF16 and AVX512-BF16, 2 threads, idle, DPN net, one gradient step per 32 samples): batch
32 fp32 29 ms vs bf16 autocast 26-29 ms (about even: the Nature CNN is overhead-bound there);
batch 128 fp32 16.6 vs bf16 11.0 ms; batch 512 fp32 12.9 vs bf16 8.5 ms: bf16 ≈ 1.5× faster
once the effective batch is large (several seeds stacked). ``bench/bench_stacked.py``
re-measures it per S (runs/bench/stacked.json): at Table 1's shape (|D|=450, batch 32, 1
thread, S = 1, 3, 5 seeds stacked, alternating rounds) bf16 ran at 0.45-0.59× fp32's samples/s
on that same CPU — the gain measured on one net at batch 128+ does not survive stacking S nets
of batch 32 each (each seed's weights are cast and its own small GEMMs run). Without native
bf16 dot products oneDNN emulates bf16 (not measured: no such CPU at hand). On CUDA bf16
autocast runs on the tensor cores of the GPUs that support it (Ampere and later; not measured
here either). So ``auto`` means: bf16 on CUDA with bf16 support, fp32 everywhere else (a CPU
with AMX-BF16 included, and MPS): ``bf16`` must be asked for on a CPU, and is refused without
native bf16. Master weights, optimiser state and the teaching-signal arithmetic stay fp32
in every case (:mod:`dpnlab.seeds.stacked`).
"""

from __future__ import annotations

from pathlib import Path

import torch

from dpnlab.errors import ConfigError


def cpu_float_mode(flush_denormal: bool) -> None:
    """Denormal floats flushed to zero (x86 FTZ/DAZ, ``torch.set_flush_denormal``) on this
    thread, and so on every thread it starts after (a thread inherits its creator's MXCSR):
    call it before the first torch op that starts OpenMP's pool.

    Why: in a long run the Adam moments of dead units (ReLU units that never fire: zero
    gradient) decay geometrically into the denormal range (< 1.2e-38), where x86 arithmetic
    is many times slower. At iteration 9 of a Table-1 DDPN run 3.2 M of the 13 M floats of its
    checkpoint were denormal (1.0 M of the 1.6 M first moments of one 3136×512 layer); one fused
    Adam step on that state took 67-77 ms, 4.8 ms flushed (1 thread, bench/bench_denormal.py),
    and the run's iterations had slowed from 575 to 781 s (272 s flushed). Only values below
    1.2e-38 change (to 0); beside weights, gradients and Adam's eps (1e-8) they are far below an ulp.
    """
    torch.set_flush_denormal(bool(flush_denormal))


PRECISIONS = ("fp32", "bf16", "auto")
#: /proc/cpuinfo flags of CPUs with native bf16 matrix/dot-product instructions.
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags() -> set[str]:
    """The CPU's feature flags (first ``flags`` line of /proc/cpuinfo; empty where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "flags":
                return set(value.split())
    except OSError:
        pass
    return set()


def cpu_has_bf16() -> bool:
    """True on a CPU with AMX-BF16 or AVX512-BF16 (by /proc/cpuinfo, else torch's capability)."""
    flags = cpu_flags()
    if flags:
        return any(f in flags for f in CPU_BF16_FLAGS)
    # no /proc/cpuinfo (macOS, Windows): torch's dispatch level; AMX/AVX512-BF16 only as "AVX512_BF16"/"AMX"
    capability = str(torch.backends.cpu.get_cpu_capability()).upper()
    return "BF16" in capability or "AMX" in capability


def device_has_bf16(device: torch.device) -> tuple[bool, str]:
    """(native bf16 on ``device``, what it needs when it lacks it: for the error message)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported()), \
            "a CUDA GPU with bf16 support (Ampere or later)"
    if device.type == "cpu":
        return cpu_has_bf16(), "a CPU with AMX-BF16 or AVX512-BF16"
    return False, "a CUDA GPU or a CPU with AMX-BF16/AVX512-BF16"


def resolve_precision(name: str, device: torch.device) -> str:
    """``"fp32"`` or ``"bf16"`` for ``learn.precision`` = ``name`` on ``device``.

    ``auto``: bf16 where the benchmark measured it faster (CUDA with bf16 support, CPUs with
    AMX-BF16/AVX512-BF16), else fp32. ``bf16`` on a device without native bf16 raises
    :class:`~dpnlab.config.ConfigError` (one line) rather than run an emulation slower than fp32.
    """
    if name not in PRECISIONS:
        raise ConfigError(f"learn.precision: must be one of {', '.join(PRECISIONS)}, got {name!r}")
    device = torch.device(device)
    if name == "fp32":
        return "fp32"
    ok, needs = device_has_bf16(device)
    if name == "auto":   # measured (bench/bench_stacked.py): bf16 is slower than fp32 on the AMX CPU here
        return "bf16" if ok and device.type == "cuda" else "fp32"
    if not ok:
        raise ConfigError(f"learn.precision: bf16 needs {needs}; {device.type} here has none "
                          f"(use learn.precision=fp32 or auto)")
    return "bf16"


STACKS = ("auto", "off", "vmap", "grouped")


def resolve_stack(name: str, device: torch.device, precision: str) -> str:
    """``learn.stack``: how a group's UpdatePNetwork runs — ``off`` (seed after seed, each
    agent's own update) or stacked (:mod:`dpnlab.seeds.stacked`, ``vmap`` or ``grouped``).

    ``auto`` follows what was measured. On this 2-core CPU (DDPN, |D|=450, U=1, S=3, 1 thread,
    alternating) the vmapped stacked update took 2.1× the time of three single updates: stacking
    amortises per-op dispatch, but every seed has its own weights, so the weight-bound work (the
    3136×512 fc layer, Adam over 1.7 M parameters) is not shared, and the grouped-conv backward
    is slower than S plain ones. So ``auto`` is ``off`` on a CPU in fp32, ``grouped`` for bf16
    (the stacked pass is where autocast lives; it was the faster stacked variant in bf16), and
    ``vmap`` on CUDA, where a batch-32 step is launch-bound and one launch for S seeds is the point.
    """
    if name not in STACKS:
        raise ConfigError(f"learn.stack: must be one of {', '.join(STACKS)}, got {name!r}")
    if name == "off" and precision == "bf16":
        raise ConfigError("learn.stack: off leaves no stacked pass for bf16 autocast to run in "
                          "(use learn.stack=auto|grouped|vmap, or learn.precision=fp32)")
    if name != "auto":
        return name
    if torch.device(device).type == "cuda":
        return "vmap"
    return "grouped" if precision == "bf16" else "off"


def resolve_parallel(name: str, device: torch.device, seeds: int, threads: int, stacked: bool) -> int:
    """``learn.parallel_seeds``: how many seeds of a group run their (seed-by-seed) updates at
    once, each in a thread of its own with one torch thread. 1 = one after another with
    ``threads`` torch threads each (what a group did before).

    ``auto`` follows what was measured: on a CPU one torch thread per update does more work per
    core than two (a Nature-CNN step at batch 32 is too small to split well: DDPN 26.3 ms a step
    on one thread against 20.9 ms on two, bench/bench_update.py), so with ``threads`` cores given
    to the job, ``min(S, threads)`` seeds are updated side by side (bench/bench_seeds.py). On
    CUDA, or when the group's update is stacked (one pass for every seed), it is 1: there is
    nothing to run beside it. A number is taken as asked (capped at S).
    """
    if name != "auto":
        return max(1, min(int(name), seeds))
    if stacked or torch.device(device).type != "cpu":
        return 1
    return max(1, min(seeds, threads))
