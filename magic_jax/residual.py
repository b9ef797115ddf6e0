"""The dynamics residual y = LPF(v_dot) - f(v, u), computed as on hardware (`eq:dyn_res_tracked_vehicle`).

v_dot is never taken from the simulator: it is the finite difference of two consecutive measured
velocities. Over one control period [t_k, t_{k+1}] the input u_k is held, so the residual of that
interval is

    y_k = (v_{k+1} - v_k) / dt - (A_n (v_k + v_{k+1}) / 2 + B_n u_k),

second-order accurate at the interval midpoint, and it is paired with the regressor of that same
interval, H_k = Phi(x_k, E_k) u_k. Low-pass filtering uses a first-order IIR filter with smoothing
factor alpha = dt / (dt + tau_f) (alpha = 1: no filtering). Filtering y and the regressor with the
same filter keeps y_f = H_f theta exact for constant theta (the "filtered regressor" of composite
adaptation); the paper filters only v_dot, which equals this when the filter is off.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def lpf_alpha(dt: float, tau_f: float) -> float:
    """Smoothing factor of a first-order low-pass filter with time constant tau_f sampled at dt."""
    return dt / (dt + tau_f)


def low_pass(previous: jnp.ndarray, new: jnp.ndarray, alpha) -> jnp.ndarray:
    """One step of the first-order IIR filter: previous + alpha (new - previous)."""
    return previous + alpha * (new - previous)


def interval_residual(v_prev, v_next, u_prev, A, B, dt) -> jnp.ndarray:
    """Unfiltered residual of one control interval: finite-difference v_dot minus the nominal f(v, u)."""
    v_dot = (v_next - v_prev) / dt
    f_nominal = A @ (0.5 * (v_prev + v_next)) + B @ u_prev
    return v_dot - f_nominal


def residuals_from_log(v: jnp.ndarray, u: jnp.ndarray, A, B, dt: float, alpha: float = 1.0) -> jnp.ndarray:
    """Residuals of a logged trajectory.

    Args:
      v: (T, n) measured states of the adaptive subsystem (velocities) at the control instants.
      u: (T, m) inputs; u[t] is held over [t, t+1].
      A, B: nominal model, constant (n, n), (n, m), or per interval (T - 1, n, n), (T - 1, n, m): the model of
        interval t evaluated at its start (a speed-dependent A_n(v_x) for the car).
      dt: control period.
      alpha: low-pass smoothing factor (1 = none).
    Returns:
      (T - 1, n): y[t] is the (filtered) residual of interval t, to be paired with v[t], u[t].
    """
    A, B = jnp.asarray(A), jnp.asarray(B)
    per_step = 0 if A.ndim == 3 else None
    raw = jax.vmap(interval_residual, in_axes=(0, 0, 0, per_step, per_step, None))(v[:-1], v[1:], u[:-1], A, B, dt)

    def step(carry, r):
        out = low_pass(carry, r, alpha)
        return out, out

    _, filtered = jax.lax.scan(step, raw[0], raw)
    return filtered
