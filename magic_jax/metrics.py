"""Tracking metrics and their statistics over seeds."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def position_rmse(p, p_d):
    """sqrt(1/L sum_i ||p_i - p_d,i||^2), the RMSE of `sec:experiments_mars_slopes_JPL`; (..., L, 2) -> (...)."""
    return jnp.sqrt(jnp.mean(jnp.sum((p - p_d) ** 2, axis=-1), axis=-1))


def velocity_rmse(v, v_ref):
    """Combined RMSE of the whole velocity error s = v - v_ref over time, ||s|| with m/s and rad/s in one norm;
    (..., L, n) -> (...).

    Kept under its old name for the reports that print it; its value depends on the units chosen. The paper's
    tables give the linear and angular errors apart: ``velocity_rmse_linear`` and ``velocity_rmse_angular``.
    """
    return jnp.sqrt(jnp.mean(jnp.sum((v - v_ref) ** 2, axis=-1), axis=-1))


def velocity_rmse_linear(v, v_ref):
    """RMSE over time of the linear body-velocity error [m/s], the paper's "v error"; (..., L, n) -> (...).

    v is laid out as ``Obs.v``: translational components first, the yaw rate omega last ((v_x, omega) tracked,
    (v_x, v_y, omega) car), so this is the norm of every component but the last.
    """
    return jnp.sqrt(jnp.mean(jnp.sum((v[..., :-1] - v_ref[..., :-1]) ** 2, axis=-1), axis=-1))


def velocity_rmse_angular(v, v_ref):
    """RMSE over time of the yaw-rate error [rad/s], the paper's "omega error" (the last component of ``Obs.v``);
    (..., L, n) -> (...)."""
    return jnp.sqrt(jnp.mean((v[..., -1] - v_ref[..., -1]) ** 2, axis=-1))


def cumulative_error_curve(v, v_ref, dt):
    """Running integral of the state-error norm ||v - v_ref|| (the cumulative error of `fig:toy_model_1`)."""
    return jnp.cumsum(jnp.linalg.norm(v - v_ref, axis=-1), axis=-1) * dt


def cumulative_error(v, v_ref, dt):
    """Integral of ||v - v_ref|| over the whole run; (..., L, n) -> (...)."""
    return cumulative_error_curve(v, v_ref, dt)[..., -1]


def seed_statistics(values) -> dict:
    """median, p25, p75, mean, std over seeds (axis 0) of a per-seed metric, over its finite values only, and
    ``n``: how many seeds those statistics cover (the others went NaN/inf; every statistic is NaN when none is
    finite). With every value finite the statistics are those of all of them."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(x.shape[0], -1) if x.ndim > 1 else x.reshape(-1)
    ok = np.isfinite(x) if x.ndim == 1 else np.isfinite(x).all(axis=1)
    x = x[ok]
    if x.shape[0] == 0:
        nan = float("nan")
        return {"median": nan, "p25": nan, "p75": nan, "mean": nan, "std": nan, "n": 0}
    return {"median": float(np.median(x)), "p25": float(np.percentile(x, 25)),
            "p75": float(np.percentile(x, 75)), "mean": float(np.mean(x)), "std": float(np.std(x)),
            "n": int(x.shape[0])}
