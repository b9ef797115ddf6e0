"""``magic_jax.release_compiled``: it frees the machine code of compiled programs (their memory maps; a process may
hold at most ``vm.max_map_count``), changes no result, and the CLI calls it between a group's experiments."""
import os

import jax
import numpy as np
import pytest

import magic_jax
from experiments import cli
from magic_jax import rollout
from magic_jax.rollout import run_monte_carlo
from tests.helpers import velocity_reference_fn, world_and_controller

DT, T = 0.05, 40


def _maps() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


def _run():
    world, wp, cp = world_and_controller(eta=0.6, dt=DT, R=3.7)   # gains no other test compiles with
    traj = run_monte_carlo(world, wp, cp, velocity_reference_fn(T, DT), jax.random.split(jax.random.key(5), 3), T)
    return np.asarray(traj.v), np.asarray(traj.theta)


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs Linux's /proc/self/maps")
def test_release_frees_compiled_code_and_changes_no_result():
    magic_jax.release_compiled()
    before = _maps()
    v0, theta0 = _run()
    assert rollout._CACHE
    held = _maps()
    assert held > before
    magic_jax.release_compiled()
    assert not rollout._CACHE
    assert _maps() < held
    v1, theta1 = _run()          # compiled again
    np.testing.assert_array_equal(v0, v1)
    np.testing.assert_array_equal(theta0, theta1)


def test_a_group_releases_compiled_programs_between_its_experiments(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setitem(cli.GROUPS, "two_of_them", ("tracked_baseline", "sim_study"))
    monkeypatch.setattr(cli, "run_experiment", lambda member, *a, **k: calls.append(("run", member)))
    monkeypatch.setattr(magic_jax, "release_compiled", lambda: calls.append(("release",)))
    monkeypatch.setenv("MAGIC_JAX_COMPILATION_CACHE", "off")
    assert cli.main(["two_of_them", "--seeds", "2", "--out", str(tmp_path)]) == 0
    assert calls == [("run", "tracked_baseline"), ("release",), ("run", "sim_study")]


def test_the_compiled_loop_cache_is_bounded_and_drops_the_least_recently_used(monkeypatch):
    monkeypatch.setattr(rollout, "CACHE_SIZE", 3)
    monkeypatch.setattr(rollout, "_CACHE", {})
    built = []

    def get(key):
        return rollout._cached_jit(key, lambda: built.append(key) or object())

    a = get("a")
    get("b")
    get("c")
    assert get("a") is a                  # a hit, which makes "a" the most recent
    get("d")                              # one too many: "b", the least recently used, goes
    assert list(rollout._CACHE) == ["c", "a", "d"]
    get("b")
    assert built == ["a", "b", "c", "d", "b"]
