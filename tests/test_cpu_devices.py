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
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)


SCRIPT = f"""
    import json, sys
    sys.path.insert(0, {ROOT!r})
    import magic_jax
    import jax, jax.numpy as jnp, numpy as np
    from magic_jax.rollout import run_monte_carlo
    from tests.helpers import velocity_reference_fn, world_and_controller
    world, wp, cp = world_and_controller(eta=0.7, dt={DT})
    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    out = {{"devices": jax.device_count()}}
    for n in (8, 6):
        traj = run_monte_carlo(world, wp, cp, velocity_reference_fn({T}, {DT}), jax.random.split(jax.random.key(0), n),
                               {T})
        out[n] = {{"devices_used": len(traj.v.sharding.device_set), "v": np.asarray(traj.v).tolist(),
                  "theta": np.asarray(traj.theta).tolist()}}
    print(json.dumps(out))
"""


def test_runs_are_sharded_over_four_cpu_devices_and_equal_one_device():
    world, wp, cp = world_and_controller(eta=0.7, dt=DT)
    import jax
    import jax.numpy as jnp

    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    res = _run({"MAGIC_JAX_CPU_DEVICES": "4"}, SCRIPT)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    assert out["8"]["devices_used"] == 4       # 8 runs: two per device
    assert out["6"]["devices_used"] == 1       # 4 does not divide 6: one device runs them all
    for n in (8, 6):
        single = run_monte_carlo(world, wp, cp, velocity_reference_fn(T, DT), jax.random.split(jax.random.key(0), n), T)
        for name in ("v", "theta"):
            got, want = np.asarray(out[str(n)][name], np.float32), np.asarray(getattr(single, name))
            assert np.all(np.isfinite(got))
            # The same per-seed program on a smaller batch: equal to float32 rounding (bitwise here on this world).
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=f"{n} runs, {name}")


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


SWEEP_SCRIPT = f"""
    import json, sys
    sys.path.insert(0, {ROOT!r})
    import magic_jax
    import jax, jax.numpy as jnp, numpy as np
    import magic_jax.sweep as sweep
    from magic_jax.rollout import trajectory_metrics
    from tests.helpers import velocity_reference_fn, world_and_controller
    sweep.CPU_RUNS_PER_DEVICE = 2            # 4 devices x 2 runs: a chunk holds 8 runs, i.e. 2 points of 3 seeds
    world, wp, _ = world_and_controller(eta=0.7, dt={DT})
    cps = [world_and_controller(eta=0.7, dt={DT}, R=r)[2] for r in (0.1, 1.0, 10.0, 30.0, 100.0)]
    keys = jax.random.split(jax.random.key(0), 3)
    out, timing = sweep.run_sweep(world, wp, cps, velocity_reference_fn({T}, {DT}), keys, {T},
                                  lambda tr: trajectory_metrics(tr, {DT}))
    print(json.dumps({{"timing": {{k: timing[k] for k in ("devices", "chunk_points", "chunks")}},
                      "metrics": {{k: np.asarray(v).tolist() for k, v in out.items()}}}}))
"""


def test_automatic_sweep_chunks_on_several_cpu_devices_are_capped_and_change_no_run():
    import jax

    from magic_jax.rollout import trajectory_metrics
    from magic_jax.sweep import run_sweep

    res = _run({"MAGIC_JAX_CPU_DEVICES": "4"}, SWEEP_SCRIPT)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["timing"] == {"devices": 4, "chunk_points": 2, "chunks": 3}
    world, wp, _ = world_and_controller(eta=0.7, dt=DT)
    cps = [world_and_controller(eta=0.7, dt=DT, R=r)[2] for r in (0.1, 1.0, 10.0, 30.0, 100.0)]
    single, timing = run_sweep(world, wp, cps, velocity_reference_fn(T, DT), jax.random.split(jax.random.key(0), 3),
                               T, lambda tr: trajectory_metrics(tr, DT))
    assert timing["chunks"] == 1                 # one device: chunks from the memory budget alone
    for k, want in single.items():
        np.testing.assert_allclose(np.asarray(out["metrics"][k], np.float32), want, rtol=1e-5, err_msg=k)


TRAIN_SCRIPT = f"""
    import json, sys
    sys.path.insert(0, {ROOT!r})
    import magic_jax
    import jax, numpy as np
    import magic_jax.meta_learning as ml
    from tests.test_cpu_devices import train_small
    assert jax.device_count() == 4
    original, constrained = ml.shard_leading, []

    def spy(x, mesh=None):          # records, at trace time, whether the chunk arrays got a sharding constraint
        out = original(x, mesh)
        constrained.append(out is not x)
        return out

    ml.shard_leading = spy
    out = train_small()
    print(json.dumps(dict(out, constrained=constrained)))
"""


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


def test_meta_training_on_four_cpu_devices_is_data_parallel_with_the_same_loss_curve():
    """The chunks of every step are split over the devices (`magic_jax.meta_learning.minibatch_cost`); the sums over
    chunks and windows are then reduced in another order, so the curve agrees to float32 tolerance, not bitwise."""
    res = _run({"MAGIC_JAX_CPU_DEVICES": "4"}, TRAIN_SCRIPT)
    assert res.returncode == 0, res.stderr[-3000:]
    sharded = json.loads(res.stdout.strip().splitlines()[-1])
    assert sharded["constrained"] and all(sharded["constrained"])   # 4 chunks per step over 4 devices
    single = train_small()
    assert len(single["loss"]) >= 4 and len(sharded["loss"]) == len(single["loss"])
    np.testing.assert_allclose(sharded["loss"], single["loss"], rtol=1e-4)
    for a, b in zip(sharded["weights"], single["weights"]):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
