"""`magic_jax.sweep`: a sweep point is the same configuration run alone; chunked, resumed and sharded sweeps agree
with one uninterrupted single-device call; bad specs fail before any work."""
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.rollout import run_monte_carlo, trajectory_metrics
from magic_jax.sweep import SweepStore, fingerprint, run_sweep, stack_points
from tests.helpers import velocity_reference_fn, world_and_controller
from tests.conftest import with_test_xla_flags

DT, T = 0.05, 120
R_VALUES = (0.1, 1.0, 10.0)


def _setup():
    world, wp, _ = world_and_controller(eta=0.7, dt=DT)
    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    cps = [world_and_controller(eta=0.7, dt=DT, R=r)[2] for r in R_VALUES]
    keys = jax.random.split(jax.random.key(0), 3)
    return world, wp, cps, velocity_reference_fn(T, DT), keys


def _metrics(traj):
    return trajectory_metrics(traj, DT)


def test_a_sweep_point_is_the_configuration_run_alone():
    world, wp, cps, make_ref, keys = _setup()
    swept, timing = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=0)
    assert swept["cumulative_error"].shape == (3, 3)
    assert timing["runs"] == 9 and timing["closed_loop_steps"] == 9 * T
    jit_metrics = jax.jit(_metrics)      # metrics are compiled in a sweep; eager NumPy-order sums differ by 1 ulp
    one_point, _ = run_sweep(world, wp, [cps[2]], make_ref, keys, T, _metrics)   # a sweep of that point alone
    for i, cp in enumerate(cps):
        alone = jit_metrics(run_monte_carlo(world, wp, cp, make_ref, keys, T))
        for k in alone:
            np.testing.assert_array_equal(swept[k][i], np.asarray(alone[k]), err_msg=f"point {i} metric {k}")
    for k in one_point:
        np.testing.assert_array_equal(swept[k][2], one_point[k][0], err_msg=k)
    assert not np.allclose(swept["cumulative_error"][0], swept["cumulative_error"][2])


def test_chunked_and_resumed_sweeps_equal_one_call(tmp_path):
    from magic_jax import sweep as sweep_module

    sweep_module._CHUNK_CACHE.clear()
    world, wp, cps, make_ref, keys = _setup()
    whole, _ = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=0)
    chunked, timing = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=2)
    assert timing["chunks"] == 2
    for k in whole:
        np.testing.assert_array_equal(chunked[k], whole[k])

    fp = fingerprint("test", R_VALUES)
    store = SweepStore(str(tmp_path / "s"), fp)
    first, t1 = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=1, store=store)
    assert t1["chunks_computed"] == 3
    os.remove(tmp_path / "s" / "chunk_00001.npz")          # as if the run had been killed before chunk 1 landed
    resumed, t2 = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=1,
                            store=SweepStore(str(tmp_path / "s"), fp))
    assert t2["chunks_computed"] == 1
    for k in whole:
        np.testing.assert_array_equal(resumed[k], whole[k])
        np.testing.assert_array_equal(first[k], whole[k])
    assert not any(n.endswith(".tmp") or ".tmp." in n for n in os.listdir(tmp_path / "s"))
    # four sweeps, every chunk of them, reused one jitted call: compiled once per chunk shape (3, 2 and 1 points)
    calls = [fn for key, (fn, _) in sweep_module._CHUNK_CACHE.items() if key[1] == make_ref and key[3] is _metrics]
    assert len(calls) == 1 and calls[0]._cache_size() == 3
    with pytest.raises(ValueError, match="another sweep"):
        SweepStore(str(tmp_path / "s"), fingerprint("something else"))


def test_bad_specs_fail_before_any_work():
    world, wp, cps, make_ref, keys = _setup()
    bad = cps[0].replace(adaptation=cps[0].adaptation.replace(Q=-cps[0].adaptation.Q))
    with pytest.raises(ValueError, match="sweep point 1"):
        run_sweep(world, wp, [cps[0], bad], make_ref, keys, T, _metrics)
    with pytest.raises(ValueError, match="memory budget"):
        run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=0, memory_budget_bytes=1e5)
    with pytest.raises(ValueError, match="memory budget"):
        run_sweep(world, wp, cps, make_ref, keys, T, _metrics, memory_budget_bytes=10.0)
    with pytest.raises(ValueError, match="at least one point"):
        run_sweep(world, wp, [], make_ref, keys, T, _metrics)
    with pytest.raises(ValueError, match="chunk_points"):
        run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=-2)
    with pytest.raises(ValueError, match="shape"):
        stack_points([{"a": jnp.zeros(2)}, {"a": jnp.zeros(3)}])


def test_a_bad_value_in_a_later_point_is_named_before_any_work(monkeypatch):
    """Points after the first are checked from the host copy of the stacked points (what the loop runs with), and
    points that cannot be stacked as given: a NaN, a wrong dt, a wrong shape, a non-numeric leaf or a boolean given
    as a number in any of them is named with its field, and nothing is compiled or run."""
    from magic_jax import sweep as sweep_module

    world, wp, cps, make_ref, keys = _setup()
    monkeypatch.setattr(sweep_module, "_chunk_fn", lambda *a, **k: pytest.fail("a chunk was built for a bad sweep"))
    a = cps[0].adaptation
    bad_points = {
        "sweep point 2: adaptation.Q contains NaN": cps[0].replace(adaptation=a.replace(Q=a.Q.at[1, 1].set(jnp.nan))),
        "sweep point 2: controller dt": cps[0].replace(dt=jnp.float32(2 * DT)),
        "sweep point 2: adaptation.Q must be": cps[0].replace(adaptation=a.replace(Q=jnp.eye(a.Q.shape[0] + 1))),
        "sweep point 2: adaptation.lam must be numeric": cps[0].replace(adaptation=a.replace(lam="fast")),
        "sweep point 2: config.enabled must be a boolean": cps[0].replace(config=cps[0].config.replace(enabled=1)),
    }
    for message, bad in bad_points.items():
        with pytest.raises(ValueError, match=message):
            run_sweep(world, wp, [cps[0], cps[1], bad], make_ref, keys, T, _metrics)
    with pytest.raises(ValueError, match="n_steps"):
        run_sweep(world, wp, cps, make_ref, keys, 0, _metrics)


def test_a_sweep_with_an_unhashable_reference_maker_runs_as_with_the_maker_itself():
    world, wp, cps, make_ref, keys = _setup()

    class Unhashable:          # no cache can key on it: the sweep draws its first reference eagerly and compiles afresh
        __hash__ = None

        def __call__(self, key):
            return make_ref(key)

    plain, _ = run_sweep(world, wp, cps[:2], make_ref, keys, T, _metrics)
    wrapped, _ = run_sweep(world, wp, cps[:2], Unhashable(), keys, T, _metrics)
    for k in plain:
        np.testing.assert_array_equal(wrapped[k], plain[k])


def test_only_leaves_that_differ_are_stacked():
    stacked, batched = stack_points([{"a": jnp.ones(2), "b": jnp.float32(1.0)}, {"a": jnp.ones(2), "b": jnp.float32(2.0)}])
    assert batched == {"a": False, "b": True}
    assert stacked["a"].shape == (2,) and stacked["b"].shape == (2,)


SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    sys.path.insert(0, {root!r})
    from magic_jax.rollout import trajectory_metrics
    from magic_jax.sweep import run_sweep
    from tests.helpers import velocity_reference_fn, world_and_controller
    assert len(jax.devices()) == 4, jax.devices()
    world, wp, _ = world_and_controller(eta=0.7, dt={dt})
    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    cps = [world_and_controller(eta=0.7, dt={dt}, R=r)[2] for r in {r_values!r}]
    keys = jax.random.split(jax.random.key(0), 3)
    out, timing = run_sweep(world, wp, cps, velocity_reference_fn({T}, {dt}), keys, {T},
                            lambda tr: trajectory_metrics(tr, {dt}), chunk_points=2)
    assert timing["devices"] == 4
    print(json.dumps({{k: np.asarray(v).tolist() for k, v in out.items()}}))
""")


def test_a_sweep_sharded_over_four_devices_equals_one_device():
    world, wp, cps, make_ref, keys = _setup()
    single, _ = run_sweep(world, wp, cps, make_ref, keys, T, _metrics, chunk_points=2)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS=with_test_xla_flags("--xla_force_host_platform_device_count=4"), JAX_PLATFORMS="cpu")
    script = SHARDED_SCRIPT.format(root=root, dt=DT, T=T, r_values=R_VALUES)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=root,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    sharded = json.loads(res.stdout.strip().splitlines()[-1])
    for k in single:
        np.testing.assert_array_equal(np.asarray(sharded[k], np.float32), single[k], err_msg=k)
