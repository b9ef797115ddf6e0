"""``MAGIC_JAX_YNN_FUSIONS`` (`magic_jax`): parsed or refused clearly, turned into the XLA flag before JAX starts,
refused once JAX has started, and the caller's own XLA_FLAGS left alone.

XLA reads XLA_FLAGS when its backends start, so every case runs in a subprocess."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

import magic_jax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("value, expected", [(None, True), ("", True), ("1", True), (" 0 ", False), ("0", False)])
def test_the_setting_is_parsed(value, expected):
    assert magic_jax._ynn_fusions_setting(value) is expected


@pytest.mark.parametrize("value", ["off", "no", "2", "false"])
def test_a_bad_setting_is_a_clear_error(value):
    with pytest.raises(ValueError, match="MAGIC_JAX_YNN_FUSIONS must be 0"):
        magic_jax._ynn_fusions_setting(value)


def _run(env_extra: dict, code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **env_extra)
    for k in ("XLA_FLAGS", "MAGIC_JAX_YNN_FUSIONS", "MAGIC_JAX_CPU_DEVICES"):
        if k not in env_extra:
            env.pop(k, None)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)


# Prints XLA_FLAGS as magic_jax left them, and whether the optimised HLO of a small reduction holds a YNN fusion.
PROBE = f"""
    import json, os, sys
    sys.path.insert(0, {ROOT!r})
    import jax, jax.numpy as jnp
    import magic_jax
    f = jax.jit(lambda a, b: jnp.sum(a[:, :, None, :] * b[:, None, :, :], -1) @ jnp.ones((4, 200)))
    args = (jnp.ones((64, 4, 4)), jnp.ones((64, 4, 4)))
    hlo = f.lower(*args).compile().as_text()
    print(json.dumps({{"flags": os.environ.get("XLA_FLAGS"), "ynn": "__ynn_fusion" in hlo}}))
"""


def _probe(env_extra: dict) -> dict:
    res = _run(env_extra, PROBE)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_off_sets_the_flag_and_xla_makes_no_ynn_fusion():
    on, off = _probe({}), _probe({"MAGIC_JAX_YNN_FUSIONS": "0"})
    assert off["flags"] == magic_jax.YNN_FLAG + "="
    assert not off["ynn"]
    if not on["ynn"]:
        pytest.skip("this XLA makes no YNN fusion for the probe by default, so off cannot be told apart")
    assert on["flags"] is None


def test_the_callers_own_xla_flags_are_kept_and_win():
    own = f"--xla_cpu_enable_fast_math=false {magic_jax.YNN_FLAG}=dot"
    assert magic_jax.ynn_off_xla_flags(own) == own
    assert magic_jax.ynn_off_xla_flags("") == magic_jax.YNN_FLAG + "="
    # end to end: other flags are kept and the setting's flag is appended before JAX starts
    out = _probe({"MAGIC_JAX_YNN_FUSIONS": "0", "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"})
    assert out["flags"] == f"--xla_cpu_enable_fast_math=false {magic_jax.YNN_FLAG}="
    assert not out["ynn"]


def test_a_setting_that_comes_too_late_says_so():
    code = f"""
        import os, sys
        sys.path.insert(0, {ROOT!r})
        import jax, jax.numpy as jnp
        jnp.zeros(1).block_until_ready()        # the backends start here
        os.environ["MAGIC_JAX_YNN_FUSIONS"] = "0"
        import magic_jax
    """
    res = _run({}, code)
    assert res.returncode != 0
    assert "MAGIC_JAX_YNN_FUSIONS=0 needs to be read before JAX runs anything" in res.stderr


def test_a_bad_setting_fails_at_import():
    res = _run({"MAGIC_JAX_YNN_FUSIONS": "off"}, f"import sys; sys.path.insert(0, {ROOT!r}); import magic_jax")
    assert res.returncode != 0 and "MAGIC_JAX_YNN_FUSIONS must be 0" in res.stderr
