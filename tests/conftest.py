import os
import platform
import shutil
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# CLI calls inside tests write no persistent cache into the checkout (experiments.cli): without the test run's
# cache below they compile afresh
os.environ.setdefault("MAGIC_JAX_COMPILATION_CACHE", "0")
# The suite compiles with LLVM's backend optimisations off (jax_disable_most_optimizations; XLA's graph passes, fusion
# included, still run), in this process and in every subprocess it starts: most of the suite's time is compiling
# small closed loops, and this cut the whole suite from 9m56s to 8m13s on the 2-core CPU (2026-12-18). What is
# computed is the same up to float rounding; the suite passes both ways. JAX_DISABLE_MOST_OPTIMIZATIONS=0 compiles as
# the experiments do.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# And with XLA's CPU backend emitting fusions through its classic elemental IR emitters, not the MLIR fusion
# emitters (--xla_cpu_use_fusion_emitters=false), for at most AVX (--xla_cpu_max_isa=AVX: no AVX2, so no fused
# multiply-adds), in this process and in every subprocess (XLA_FLAGS is inherited; a test that builds a subprocess's
# XLA_FLAGS itself passes them through ``with_test_xla_flags``). The MLIR emitters are most of the time XLA takes to
# compile the suite's closed loops: one constant-Phi closed loop compiled in 5.3-6.7 s with them and 2.8-3.4 s without
# (2026-12-23, 2-core CPU). The same HLO is compiled: XLA's graph passes, fusion decisions included, are unchanged.
# Without the ISA cap the classic emitters contract a multiply and an add into an FMA in a fusion's vectorised loop
# but not in its remainder, so the same per-seed computation rounds differently with the batch size (7 of the suite's
# bit-for-bit tests fail: a sweep point vs the point run alone, chunked vs one call, ...); with it they pass. What is
# computed is the same up to float rounding. MAGIC_JAX_TEST_FUSION_EMITTERS=1 compiles with XLA's default emitters
# and ISA, as the experiments do; so does a CPU other than x86-64 (AVX is an x86 ISA; untried elsewhere).
TEST_XLA_FLAGS = (() if os.environ.get("MAGIC_JAX_TEST_FUSION_EMITTERS", "0").strip() == "1"
                  or platform.machine().lower() not in ("x86_64", "amd64")
                  else ("--xla_cpu_use_fusion_emitters=false", "--xla_cpu_max_isa=AVX"))


def with_test_xla_flags(flags: str = "") -> str:
    """``flags`` (an XLA_FLAGS value) with the suite's XLA flags added, but for those ``flags`` sets itself."""
    extra = [f for f in TEST_XLA_FLAGS if f.split("=")[0] not in flags]
    return " ".join([flags.strip(), *extra]).strip()


if with_test_xla_flags(os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = with_test_xla_flags(os.environ.get("XLA_FLAGS", ""))
import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

# One JAX persistent compilation cache per test run, in a fresh temporary folder that the run removes at its end:
# shared by both xdist workers and by every subprocess a test starts (CLI runs, the float64 run), so the many
# tests that build the same closed loop compile it once. No test reads a cache that an earlier run or the checkout
# left. A cached executable is the compiled program itself, so no result changes. MAGIC_JAX_TEST_CACHE=0: off.
TEST_CACHE_ENV = "MAGIC_JAX_TEST_CACHE_DIR"
MIN_COMPILE_S = "0.1"


def _use_cache(path: str) -> None:
    os.environ.update({"MAGIC_JAX_COMPILATION_CACHE": path, "JAX_COMPILATION_CACHE_DIR": path,
                       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": MIN_COMPILE_S})
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(MIN_COMPILE_S))


def pytest_configure(config):
    if os.environ.get("MAGIC_JAX_TEST_CACHE", "1").strip().lower() in ("0", "off", "false", ""):
        return
    path = os.environ.get(TEST_CACHE_ENV)
    if path is None:   # the controller (or a run without xdist): workers inherit the folder through the environment
        path = tempfile.mkdtemp(prefix="magic-jax-test-cache-")
        os.environ[TEST_CACHE_ENV] = path
        config._magic_jax_test_cache = path
    _use_cache(path)


def pytest_unconfigure(config):
    path = getattr(config, "_magic_jax_test_cache", None)
    if path is not None:
        shutil.rmtree(path, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Tests marked slow run first (a stable sort keeps every other order): under ``-n 2`` the long ones then start
    early and the short ones fill in around them, so the two workers finish closer together."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
