"""`experiments.harness.run_in_batches`: the seeds run in calls of one batch size (the last filled up), so runs of
other seed counts share that compiled loop, and every seed's row is the one a single call over all seeds gives."""
import jax
import numpy as np
import pytest

from experiments import harness
from magic_jax import rollout
from tests.helpers import velocity_reference_fn, world_and_controller

DT, T = 0.05, 30
MAKE_REF = velocity_reference_fn(T, DT)


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_batched_rows_equal_one_call_and_share_one_loop():
    world, wp, cp = world_and_controller(dt=DT)
    keys = harness.seed_keys(range(7))
    whole = harness.run_in_batches(world, wp, cp, MAKE_REF, keys, T)
    rollout._CACHE.clear()
    batched = harness.run_in_batches(world, wp, cp, MAKE_REF, keys, T, batch_size=3)   # 3 + 3 + 1 (filled to 3)
    assert jax.tree.leaves(batched)[0].shape[0] == 7
    _leaves_equal(whole, batched)
    programs = set(rollout._CACHE)
    assert [f._cache_size() for f in rollout._CACHE.values()] == [1]   # one compiled loop, for batches of 3
    # fewer seeds than the batch: the same compiled loop (keys filled up to 3), the first seeds' rows
    few = harness.run_in_batches(world, wp, cp, MAKE_REF, keys[:2], T, batch_size=3)
    assert set(rollout._CACHE) == programs
    assert [f._cache_size() for f in rollout._CACHE.values()] == [1]   # still the one program of batch 3
    _leaves_equal(jax.tree.map(lambda x: x[:2], whole), jax.tree.map(np.asarray, few))


def test_evaluate_batch_size_gives_the_same_statistics():
    world, wp, cp = world_and_controller(dt=DT)
    quiet = lambda *a, **k: None   # noqa: E731
    one, _ = harness.evaluate(world, wp, {"c": cp}, MAKE_REF, range(5), T, say=quiet, keep=False)
    two, _ = harness.evaluate(world, wp, {"c": cp}, MAKE_REF, range(5), T, say=quiet, keep=False, batch_size=2)
    assert one == two


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "4", float("nan")])
def test_bad_batch_size_is_a_value_error(bad):
    world, wp, cp = world_and_controller(dt=DT)
    with pytest.raises(ValueError, match="batch_size"):
        harness.run_in_batches(world, wp, cp, MAKE_REF, harness.seed_keys(range(4)), T, batch_size=bad)


def test_no_keys_is_a_value_error():
    world, wp, cp = world_and_controller(dt=DT)
    with pytest.raises(ValueError, match="keys"):
        harness.run_in_batches(world, wp, cp, MAKE_REF, harness.seed_keys(range(3))[:0], T, batch_size=2)


def test_seed_counts_are_positive_integers_and_the_car_checks_its_sweep_seeds_first():
    import dataclasses

    from experiments import ackermann

    assert harness.seed_count(np.int64(3), "n") == 3 and harness.seed_count(None, "n", none_ok=True) is None
    for bad in (0, -2, 2.5, "3", True, np.bool_(True), None):
        with pytest.raises(ValueError, match="n must be a positive number of seeds"):
            harness.seed_count(bad, "n")
    config = dataclasses.replace(ackermann.default_config(), sweep_seeds=0)
    with pytest.raises(ValueError, match="sweep_seeds"):
        ackermann.run([0], config=config, figures=False, verbose=False)


def test_evaluate_groups_returns_every_controller_in_the_given_order_and_lines_up_its_labels():
    world, wp, cp = world_and_controller(dt=DT)
    lines = []
    held = cp.replace(config=cp.config.replace(enabled=np.asarray(False)))
    groups = [(world, wp, {"second": cp}, ""), (world, wp, {"first": held, "third": cp}, " (other world)")]
    stats, trajs = harness.evaluate_groups(groups, MAKE_REF, range(3), T, order=["first", "second", "third"],
                                           label="x", say=lambda s, **k: lines.append(s))
    assert list(stats) == list(trajs) == ["first", "second", "third"]
    assert stats["second"] == stats["third"] != stats["first"]
    columns = {line.index(name) for line, name in zip(lines, ["second", "first", "third"])}
    assert len(columns) == 1                                    # the names start in one column
    with pytest.raises(ValueError, match="order must name every controller"):
        harness.evaluate_groups(groups, MAKE_REF, range(3), T, order=["first", "second"], say=lambda *a, **k: None)
