"""Property-based tests (hypothesis): the velocity metrics, the controller step and both adaptation laws.

Inputs are drawn as arrays of fixed shapes so that every example reuses one compiled function.
"""
import types

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from magic_jax import metrics
from magic_jax.report import metrics_table
from magic_jax.rollout import trajectory_metrics


def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=32)


# ----------------------------------------------------------------------------------------------------
# Velocity metrics: the linear [m/s] and angular [rad/s] errors apart, the combined one labelled

SEEDS, STEPS = 3, 40


@jax.jit
def _velocity_metrics(v, v_ref):
    return (metrics.velocity_rmse_linear(v, v_ref), metrics.velocity_rmse_angular(v, v_ref),
            metrics.velocity_rmse(v, v_ref))


@settings(max_examples=100, deadline=None)
@given(v=hnp.arrays(np.float32, (2, SEEDS, STEPS, 2), elements=floats(-3.0, 3.0)),
       car=hnp.arrays(np.float32, (2, SEEDS, STEPS, 3), elements=floats(-3.0, 3.0)))
def test_linear_and_angular_velocity_rmse_are_the_components_of_the_combined_one(v, car):
    """Tracked (v_x, omega) and car (v_x, v_y, omega) layouts: linear = RMSE of the translational components,
    angular = RMSE of omega, linear^2 + angular^2 = combined^2; changing omega's unit (rad/s -> deg/s) leaves the
    linear error exactly as it was and scales the angular one, while the combined one mixes both."""
    for (x, x_ref) in (v, car):
        e = x.astype(np.float64) - x_ref
        lin, ang, comb = (np.asarray(a, np.float64) for a in _velocity_metrics(x, x_ref))
        np.testing.assert_allclose(lin, np.sqrt((e[..., :-1] ** 2).sum(-1).mean(-1)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ang, np.sqrt((e[..., -1] ** 2).mean(-1)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(lin ** 2 + ang ** 2, comb ** 2, rtol=1e-4, atol=1e-6)
        deg = np.concatenate([x[..., :-1], x[..., -1:] * np.float32(180 / np.pi)], -1)
        deg_ref = np.concatenate([x_ref[..., :-1], x_ref[..., -1:] * np.float32(180 / np.pi)], -1)
        lin_d, ang_d, _ = (np.asarray(a, np.float64) for a in _velocity_metrics(deg, deg_ref))
        np.testing.assert_array_equal(lin_d, lin)
        np.testing.assert_allclose(ang_d, ang * 180 / np.pi, rtol=1e-4, atol=1e-4)


def test_trajectory_metrics_and_tables_report_linear_and_angular_errors_apart():
    """v_x off by 0.3 m/s, omega off by 0.4 rad/s throughout: 0.3 and 0.4 apart (the combined 0.5, labelled)."""
    v_ref = np.zeros((2, 50, 2), np.float32)
    v = v_ref + np.array([0.3, 0.4], np.float32)
    traj = types.SimpleNamespace(pose=np.zeros((2, 50, 3), np.float32), p_d=np.zeros((2, 50, 2), np.float32),
                                 v=jnp.asarray(v), v_ref=jnp.asarray(v_ref))
    m = trajectory_metrics(traj, 0.05)
    np.testing.assert_allclose(m["velocity_rmse_linear"], 0.3, rtol=1e-6)
    np.testing.assert_allclose(m["velocity_rmse_angular"], 0.4, rtol=1e-6)
    np.testing.assert_allclose(m["velocity_rmse"], 0.5, rtol=1e-6)
    stats = {"pd": {k: metrics.seed_statistics(np.asarray(a)) for k, a in m.items()}}
    head = metrics_table(stats).splitlines()[0]
    assert "velocity_rmse_linear [m/s]" in head and "velocity_rmse_angular [rad/s]" in head
    assert "combined" in metrics_table(stats, metrics=("position_rmse", "velocity_rmse")).splitlines()[0]
