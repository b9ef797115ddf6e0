import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# CLI calls inside tests compile afresh and write no persistent cache into the checkout (experiments.cli)
os.environ.setdefault("MAGIC_JAX_COMPILATION_CACHE", "0")
import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
