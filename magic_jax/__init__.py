"""MAGIC-VFM in JAX.

Opt-in, read at import: ``MAGIC_JAX_CPU_DEVICES`` ("auto": one JAX CPU device per core this process may use; a
number N >= 1: N devices; unset or "0": JAX's default, one) splits the JAX CPU backend into that many devices, so
that closed loops (`magic_jax.rollout.monte_carlo`, `magic_jax.sweep.run_sweep`) shard their runs over the cores:
XLA's CPU backend runs one device's program on about one core. It must be read before JAX starts its backends;
set after that, it raises. It does nothing where JAX's default device is not the CPU. Splitting changes the
batch each device computes, and with it float32 rounding (as the batch size does), so it stays off by default.

Opt-in, read at import: ``MAGIC_JAX_YNN_FUSIONS`` ("1" or unset: XLA's default; "0": off) decides whether XLA's
CPU backend hands matrix products and reductions to its YNNPACK library fusions. With them (JAX 0.10's default)
every small reduction of the vmapped controller (the 2-4-term sums of `magic_jax.small_ops`) is one library call
per step, slower than XLA's own loop: at 1 024 seeds off runs the DNN-Phi closed loop about 1.5x faster on one CPU
device and 1.7x on two (BENCHMARKS.md). It reorders float32 sums, so results move at rounding level and it stays
at XLA's default unless asked for. Off appends ``--xla_cpu_experimental_ynn_fusion_type=`` (no fusion types) to
``XLA_FLAGS``, which XLA reads when its backends start: set after that, it raises.
"""
from __future__ import annotations

import os


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity, which container limits set where the OS reports them)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _cpu_devices_setting(value: str | None) -> int:
    """The device count ``MAGIC_JAX_CPU_DEVICES`` asks for (0: leave JAX's default)."""
    if value is None or value.strip() in ("", "0"):
        return 0
    if value.strip() == "auto":
        return usable_cores()
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 1:
        raise ValueError(f"MAGIC_JAX_CPU_DEVICES must be 'auto', 0 or a positive device count, got {value!r}")
    return n


def _apply_cpu_devices() -> None:
    n = _cpu_devices_setting(os.environ.get("MAGIC_JAX_CPU_DEVICES"))
    if n == 0:
        return
    import jax
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as e:
        raise RuntimeError(f"MAGIC_JAX_CPU_DEVICES={os.environ['MAGIC_JAX_CPU_DEVICES']} needs to be read before "
                           f"JAX runs anything: import magic_jax before the first JAX computation ({e})") from None


YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def _jax_backends_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def _ynn_fusions_setting(value: str | None) -> bool:
    """Whether ``MAGIC_JAX_YNN_FUSIONS`` leaves XLA's YNNPACK fusions on (XLA's default) or turns them off."""
    if value is None or value.strip() in ("", "1"):
        return True
    if value.strip() == "0":
        return False
    raise ValueError(f"MAGIC_JAX_YNN_FUSIONS must be 0 (off) or 1 (XLA's default), got {value!r}")


def ynn_off_xla_flags(flags: str) -> str:
    """``flags`` (XLA_FLAGS) with the YNN fusions off: the flag appended, unless the caller's flags set it already
    (theirs win)."""
    return flags if YNN_FLAG in flags else f"{flags} {YNN_FLAG}=".strip()


def _apply_ynn_fusions() -> None:
    if _ynn_fusions_setting(os.environ.get("MAGIC_JAX_YNN_FUSIONS")):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if ynn_off_xla_flags(flags) == flags:
        return
    import sys

    if "jax" in sys.modules and _jax_backends_started():
        raise RuntimeError("MAGIC_JAX_YNN_FUSIONS=0 needs to be read before JAX runs anything (XLA reads XLA_FLAGS "
                           "when its backends start): import magic_jax before the first JAX computation")
    os.environ["XLA_FLAGS"] = ynn_off_xla_flags(flags)


_apply_ynn_fusions()
_apply_cpu_devices()


def release_compiled() -> None:
    """Drop every compiled program this process holds: the project's caches of jitted closed loops
    (`magic_jax.rollout`), sweep chunks (`magic_jax.sweep`) and basis initialisers (`magic_jax.networks`), and JAX's
    own (``jax.clear_caches``). Results do not change: a program needed again is compiled again (or read from the
    persistent compilation cache). On the CPU every compiled program keeps memory maps of its machine code, and a
    process may hold at most ``vm.max_map_count`` (65 530 by default) of them, so a process that runs several
    experiments (``python -m experiments eval_mjx``) calls this between them."""
    import gc

    import jax

    from magic_jax import networks, rollout, sweep

    rollout._CACHE.clear()
    sweep._CHUNK_CACHE.clear()
    networks._initialiser.cache_clear()
    jax.clear_caches()
    gc.collect()
