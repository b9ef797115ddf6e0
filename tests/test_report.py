"""magic_jax.report: the compile clock every summary.json records."""


def test_compile_seconds_counts_a_new_compile_and_resets():
    import jax
    import jax.numpy as jnp

    from magic_jax.report import TIMING_KEYS, compile_seconds

    compile_seconds(reset=True)
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.25)(jnp.arange(7.0))   # a function never compiled before
    c = compile_seconds(reset=True)
    assert c["xla_compiles"] >= 1 and c["xla_compile_s"] > 0 and c["total_s"] >= c["xla_compile_s"]
    assert compile_seconds()["xla_compiles"] == 0
    assert "compile" in TIMING_KEYS      # two runs of one command may differ here and only here
