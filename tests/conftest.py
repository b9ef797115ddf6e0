import os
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
