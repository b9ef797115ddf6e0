"""``MAGIC_JAX_CPU_DEVICES`` (`magic_jax`): the setting is parsed or refused clearly, and a Monte-Carlo run on
several CPU devices shards its runs over them and computes what one device computes.

The device count must be set before JAX starts its backends, so the multi-device runs are subprocesses."""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import magic_jax
from magic_jax.rollout import run_monte_carlo
from magic_jax.sharding import shard_leading
from tests.conftest import with_test_xla_flags
from tests.helpers import velocity_reference_fn, world_and_controller

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT, T = 0.05, 100


@pytest.mark.parametrize("value, expected", [(None, 0), ("", 0), ("0", 0), (" 3 ", 3), ("1", 1)])
def test_the_setting_is_parsed(value, expected):
    assert magic_jax._cpu_devices_setting(value) == expected


def test_auto_is_the_cores_this_process_may_use():
    n = magic_jax._cpu_devices_setting("auto")
    assert n >= 1
    if hasattr(os, "sched_getaffinity"):
        assert n == len(os.sched_getaffinity(0))


@pytest.mark.parametrize("value", ["-2", "two", "1.5", "all"])
def test_a_bad_setting_is_a_clear_error(value):
    with pytest.raises(ValueError, match="MAGIC_JAX_CPU_DEVICES"):
        magic_jax._cpu_devices_setting(value)


def test_on_one_device_shard_leading_changes_nothing():
    import jax
    import jax.numpy as jnp

    if jax.device_count() != 1:
        pytest.skip("this process sees several devices")
    x = jnp.arange(8.0)
    assert shard_leading(x) is x


def _run(env_extra: dict, code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **env_extra)
    env.pop("XLA_FLAGS", None)
    if with_test_xla_flags():   # the suite's XLA flags (tests/conftest.py), without the caller's others
        env["XLA_FLAGS"] = with_test_xla_flags()
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)


# One subprocess on 4 CPU devices runs the three workloads below (JAX starts once for all of them).
FOUR_DEVICE_SCRIPT = f"""
    import json, sys
    sys.path.insert(0, {ROOT!r})
    import magic_jax
    import jax
    import magic_jax.meta_learning as ml
    import magic_jax.sweep as sweep
    from tests import test_cpu_devices as t
    assert jax.device_count() == 4
    original, constrained = ml.shard_leading, []

    def spy(x, mesh=None):          # records, at trace time, whether the chunk arrays got a sharding constraint
        out = original(x, mesh)
        constrained.append(out is not x)
        return out

    ml.shard_leading = spy
    sweep.CPU_RUNS_PER_DEVICE = 2   # 4 devices x 2 runs: a chunk holds 8 runs, i.e. 2 points of 3 seeds
    print(json.dumps({{"devices": jax.device_count(), "monte_carlo": t.monte_carlo_small(), "sweep": t.sweep_small(),
                      "train": dict(t.train_small(), constrained=constrained)}}))
"""


@pytest.fixture(scope="module")
def four_devices() -> dict:
    res = _run({"MAGIC_JAX_CPU_DEVICES": "4"}, FOUR_DEVICE_SCRIPT)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def monte_carlo_small() -> dict:
    """run_monte_carlo of the constant-Phi analytic world with noise, 8 and 6 runs: v, theta and the devices used."""
    import jax
    import jax.numpy as jnp

    world, wp, cp = world_and_controller(eta=0.7, dt=DT)
    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    out = {}
    for n in (8, 6):
        traj = run_monte_carlo(world, wp, cp, velocity_reference_fn(T, DT), jax.random.split(jax.random.key(0), n), T)
        out[str(n)] = {"devices_used": len(traj.v.sharding.device_set), "v": np.asarray(traj.v).tolist(),
                       "theta": np.asarray(traj.theta).tolist()}
    return out


def sweep_small() -> dict:
    """An automatically chunked 5-point x 3-seed sweep: its chunking and metrics."""
    import jax

    from magic_jax.rollout import trajectory_metrics
    from magic_jax.sweep import run_sweep

    world, wp, _ = world_and_controller(eta=0.7, dt=DT)
    cps = [world_and_controller(eta=0.7, dt=DT, R=r)[2] for r in (0.1, 1.0, 10.0, 30.0, 100.0)]
    out, timing = run_sweep(world, wp, cps, velocity_reference_fn(T, DT), jax.random.split(jax.random.key(0), 3), T,
                            lambda tr: trajectory_metrics(tr, DT))
    return {"timing": {k: timing[k] for k in ("devices", "chunk_points", "chunks")},
            "metrics": {k: np.asarray(v).tolist() for k, v in out.items()}}


def train_small() -> dict:
    """20 meta-training steps on a small synthetic log (4 chunks per step): the loss curve and the final weights."""
    import jax

    from magic_jax import dataset, meta_learning as ml

    log, _, _ = dataset.synthetic_log(jax.random.key(3), num_trajectories=3, num_steps=1500, feature_dim=5)
    cfg = ml.TrainConfig(steps=20, hidden=(32, 32), window_min_s=1.2, window_max_s=6.0, chunk_s=12.0,
                         chunks_per_step=4, batch_windows=32, val_windows=64, log_every=5, eval_every=10,
                         checkpoint_every=10)
    res = ml.train(cfg, log)
    return {"loss": [float(h["loss"]) for h in res.history if "loss" in h],
            "weights": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(res.basis.params)]}


def test_runs_are_sharded_over_four_cpu_devices_and_equal_one_device(four_devices):
    out = four_devices["monte_carlo"]
    assert four_devices["devices"] == 4
    assert out["8"]["devices_used"] == 4       # 8 runs: two per device
    assert out["6"]["devices_used"] == 1       # 4 does not divide 6: one device runs them all
    single = monte_carlo_small()
    for n in ("8", "6"):
        assert single[n]["devices_used"] == 1
        for name in ("v", "theta"):
            got, want = np.asarray(out[n][name], np.float32), np.asarray(single[n][name], np.float32)
            assert np.all(np.isfinite(got))
            # The same per-seed program on a smaller batch: equal to float32 rounding.
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=f"{n} runs, {name}")


def test_automatic_sweep_chunks_on_several_cpu_devices_are_capped_and_change_no_run(four_devices):
    out = four_devices["sweep"]
    assert out["timing"] == {"devices": 4, "chunk_points": 2, "chunks": 3}
    single = sweep_small()
    assert single["timing"]["chunks"] == 1       # one device: chunks from the memory budget alone
    for k, want in single["metrics"].items():
        np.testing.assert_allclose(np.asarray(out["metrics"][k], np.float32), np.asarray(want, np.float32),
                                   rtol=1e-5, err_msg=k)


def test_meta_training_on_four_cpu_devices_is_data_parallel_with_the_same_loss_curve(four_devices):
    """The chunks of every step are split over the devices (`magic_jax.meta_learning.minibatch_cost`); the sums over
    chunks and windows are then reduced in another order, so the curve agrees to float32 tolerance, not bitwise."""
    sharded = four_devices["train"]
    assert sharded["constrained"] and all(sharded["constrained"])   # 4 chunks per step over 4 devices
    single = train_small()
    assert len(single["loss"]) >= 4 and len(sharded["loss"]) == len(single["loss"])
    np.testing.assert_allclose(sharded["loss"], single["loss"], rtol=1e-4)
    for a, b in zip(sharded["weights"], single["weights"]):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)


def test_a_setting_that_comes_too_late_says_so():
    code = f"""
        import os, sys
        sys.path.insert(0, {ROOT!r})
        import jax, jax.numpy as jnp
        jnp.zeros(1).block_until_ready()        # the backends start here
        os.environ["MAGIC_JAX_CPU_DEVICES"] = "2"
        import magic_jax
    """
    res = _run({}, code)
    assert res.returncode != 0
    assert "MAGIC_JAX_CPU_DEVICES=2 needs to be read before JAX runs anything" in res.stderr


def test_a_bad_setting_fails_at_import():
    res = _run({"MAGIC_JAX_CPU_DEVICES": "many"}, f"import sys; sys.path.insert(0, {ROOT!r}); import magic_jax")
    assert res.returncode != 0 and "MAGIC_JAX_CPU_DEVICES must be 'auto'" in res.stderr
