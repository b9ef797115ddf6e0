"""One Monte-Carlo seed going NaN never poisons the others: the harness records which seed and at which step,
and every statistic says how many seeds it covers (issue 15, item 4)."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import harness
from magic_jax.metrics import seed_statistics
from magic_jax.rollout import RANDOMIZE_STREAM, divergence_record
from tests.helpers import velocity_reference_fn, world_and_controller

DT, T = 0.05, 40


@dataclasses.dataclass(frozen=True)
class PoisonedWorld:
    """The analytic tracked world, whose state turns NaN at step ``params['nan_step']`` (never when -1)."""

    inner: object

    @property
    def dt(self):
        return self.inner.dt

    @property
    def feature_dim(self):
        return self.inner.feature_dim

    def reset(self, params, key):
        return self.inner.reset(params["inner"], key), jnp.int32(0)

    def step(self, params, state, u):
        ws, t = state
        ws = self.inner.step(params["inner"], ws, u)
        poison = t + 1 == params["nan_step"]
        ws = jax.tree.map(lambda x: jnp.where(poison, jnp.nan, x) if jnp.issubdtype(x.dtype, jnp.floating) else x, ws)
        return ws, t + 1

    def observe(self, params, state):
        return self.inner.observe(params["inner"], state[0])


@dataclasses.dataclass(frozen=True)
class PoisonSeed:
    """randomize(params, key): sets ``nan_step`` to ``params['poison_step']`` for the one seed whose
    randomisation key is ``params['poison_key']``."""

    def __call__(self, params, key):
        hit = jnp.all(jax.random.key_data(key) == params["poison_key"])
        return {**params, "nan_step": jnp.where(hit, params["poison_step"], -1)}


def _target(seed):
    return jax.random.key_data(jax.random.fold_in(jax.random.key(seed), RANDOMIZE_STREAM))


MAKE_REF = velocity_reference_fn(T, DT)
SEEDS = [0, 1, 2, 3]


def quiet(*a, **k):
    return None


@pytest.fixture(scope="module")
def runs():
    """The same four seeds, once with seed 2 turned NaN at step 17, once without (one compiled closed loop)."""
    inner, wp, cp = world_and_controller(eta=0.7, dt=DT)
    world = PoisonedWorld(inner)
    params = {"inner": wp, "nan_step": jnp.int32(-1), "poison_key": _target(2), "poison_step": jnp.int32(17)}
    controllers = {"constant_phi": cp}
    bad = harness.evaluate(world, params, controllers, MAKE_REF, SEEDS, T, randomize=PoisonSeed(), say=quiet)
    clean = harness.evaluate(world, {**params, "poison_step": jnp.int32(-1)}, controllers, MAKE_REF, SEEDS, T,
                             randomize=PoisonSeed(), say=quiet)
    return bad, clean


@pytest.mark.slow
def test_one_diverging_seed_is_recorded_and_leaves_the_others_bitwise_unchanged(runs):
    (stats, trajs), (clean, clean_trajs) = runs
    st = stats["constant_phi"]
    assert st["n_seeds"] == 4 and st["n_finite"] == 3
    assert st["diverged_seeds"] == [{"seed": 2, "step": 17}]
    assert st["cumulative_error"]["n"] == 3 and np.isfinite(st["cumulative_error"]["median"])
    assert np.isnan(trajs["constant_phi"].pose[2, 17:]).all() and np.isfinite(trajs["constant_phi"].pose[2, :17]).all()
    # the other seeds' runs are those of the run where no seed diverged, to the bit
    for name in ("pose", "v", "u", "theta", "Gamma"):
        np.testing.assert_array_equal(getattr(trajs["constant_phi"], name)[[0, 1, 3]],
                                      getattr(clean_trajs["constant_phi"], name)[[0, 1, 3]])
    c = clean["constant_phi"]
    assert c["diverged_seeds"] == [] and c["n_finite"] == 4 and c["cumulative_error"]["n"] == 4
    # and the statistics are those of the three finite seeds alone
    per_seed = harness.trajectory_metrics(clean_trajs["constant_phi"], DT)["cumulative_error"]
    assert st["cumulative_error"] == seed_statistics(np.asarray(per_seed)[[0, 1, 3]])
    json.dumps(st, allow_nan=False)   # the record is plain JSON


@pytest.mark.slow
def test_statistics_leave_out_a_seed_whose_metrics_are_finite_but_whose_run_diverged_late(runs):
    """NaN only in the last step's u: the metrics stay finite, but the seed is still left out and recorded."""
    traj = runs[1][1]["constant_phi"]
    traj = traj.replace(u=traj.u.copy())
    traj.u[1, T - 1, 0] = np.inf
    st = harness.controller_statistics(traj, DT, seeds=[10, 11, 12, 13])
    assert st["diverged_seeds"] == [{"seed": 11, "step": T - 1}] and st["n_finite"] == 3
    assert all(st[m]["n"] == 3 for m in ("cumulative_error", "position_rmse", "velocity_rmse"))
    assert np.isfinite(harness.trajectory_metrics(traj, DT)["cumulative_error"]).all()


def test_seed_statistics_counts_what_it_covers():
    s = seed_statistics([1.0, 2.0, np.nan, 4.0, np.inf])
    assert s["n"] == 3 and s["median"] == 2.0 and s["mean"] == pytest.approx(7 / 3)
    assert seed_statistics([1.0, 2.0, 3.0]) == {"median": 2.0, "p25": 1.5, "p75": 2.5, "mean": 2.0,
                                                "std": pytest.approx(np.std([1.0, 2.0, 3.0])), "n": 3}
    none = seed_statistics([np.nan, np.nan])
    assert none["n"] == 0 and np.isnan(none["median"])


@pytest.mark.slow
def test_divergence_record_of_a_single_run_and_wrong_seed_count(runs):
    one = jax.tree.map(lambda x: x[2], runs[0][1]["constant_phi"])   # seed 2's run alone, (T, ...)
    assert divergence_record(one) == {"n_seeds": 1, "n_finite": 0, "diverged_seeds": [{"seed": 0, "step": 17}]}
    with pytest.raises(ValueError, match="seeds names 2 runs"):
        divergence_record(one, seeds=[0, 1])


def test_metrics_table_says_which_seeds_diverged():
    from magic_jax.report import metrics_table

    st = {m: seed_statistics([1.0, np.nan, 3.0]) for m in ("cumulative_error", "position_rmse")}
    st.update(n_seeds=3, n_finite=2, diverged_seeds=[{"seed": 7, "step": 12}])
    table = metrics_table({"dnn_phi": st}, metrics=("cumulative_error", "position_rmse"))
    assert "2 [1.5, 2.5] (n = 2 of 3)" in table
    assert "dnn_phi: 1 of 3 seeds went non-finite (seed 7 at step 12); their statistics cover the other 2." in table
    healthy = {m: seed_statistics([1.0, 2.0, 3.0]) for m in ("cumulative_error",)}
    healthy.update(n_seeds=3, n_finite=3, diverged_seeds=[])
    assert "n =" not in metrics_table({"pd": healthy}, metrics=("cumulative_error",))


def test_a_sweep_point_records_its_diverged_seeds():
    from experiments.sweep import _divergence

    m = {"cumulative_error": np.array([[1.0, np.nan, 2.0], [1.0, 2.0, 3.0]]),
         "position_rmse": np.array([[1.0, 1.0, np.inf], [1.0, 2.0, 3.0]])}
    assert _divergence(m, 0, [10, 11, 12]) == {"n_seeds": 3, "n_finite": 1,
                                               "diverged_seeds": [{"seed": 11, "step": None}, {"seed": 12, "step": None}]}
    assert _divergence(m, 1, [10, 11, 12]) == {"n_seeds": 3, "n_finite": 3, "diverged_seeds": []}
