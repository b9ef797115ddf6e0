"""FROZEN COPY of magic_jax/control.py before the vehicle-generic law interface (commit 7bcddf9).

Kept only as the reference that tests/test_control_interface.py holds the new interface against; do not
use it elsewhere or change it. The regularised solve and `eq:main_controller` itself, which the refactor moved
to `magic_jax.laws` unchanged (and which tests/test_adaptation.py checks against NumPy's SVD), are imported
from there; what is frozen here is the controller's bookkeeping that the interface replaced.

The tracking controller `eq:main_controller` with composite adaptation (Algorithm 2).

One code path serves every controller of the paper:

* nonlinear PD: ``AdaptationConfig(enabled=False)`` with theta_0 = 0 (so B_n + Phi theta = B_n);
* constant Phi (`eq:constant_phi`) with theta_0 = 0, with or without adaptation;
* any basis Phi (e.g. the DNN) with theta_0 from training, with or without adaptation.

Per control step (Algorithm 2): evaluate Phi(v, E); form the hardware-style residual y of the last
interval (`eq:dyn_res_tracked_vehicle`, see `magic_jax.residual`); s = v - v_ref (`eq:s_definition`);
u = -(B_n + Phi theta_hat)^-1 [K s + A v_ref - v_ref_dot] (`eq:main_controller`); then update theta_hat
and Gamma (`magic_jax.adaptation`).

B_n + Phi theta_hat can become singular. The inverse is applied through its SVD with the singular values
floored at ``sigma_floor`` (sign and direction kept), so u stays finite; ``info.singular`` flags the steps
where the floor was active, and ``info.saturated`` those where the input limits clipped u.
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from magic_jax.adaptation import (AdaptationConfig, AdaptationGains, AdaptationState, adaptation_step,
                                  init_adaptation)
from magic_jax.basis import control_matrix_correction, regressor
from magic_jax.control import as_matrix   # moved out of make_controller unchanged
# The solve and eq:main_controller moved to magic_jax.laws unchanged; the bookkeeping below is what is frozen.
from magic_jax.laws import tracking_control, tracking_error
from magic_jax.residual import interval_residual, low_pass


@struct.dataclass
class TrackingGains:
    k_d: jnp.ndarray                 # (n,) diagonal of K = diag(k_dx, k_domega)
    u_min: jnp.ndarray = -jnp.inf    # () or (m,) input limits
    u_max: jnp.ndarray = jnp.inf
    sigma_floor: jnp.ndarray = 1e-3  # floor on the singular values of B_n + Phi theta_hat
    lpf_alpha: jnp.ndarray = 1.0     # residual low-pass smoothing factor (1 = unfiltered)


@struct.dataclass
class ControllerParams:
    A: jnp.ndarray                # (n, n) nominal A_n
    B: jnp.ndarray                # (n, m) nominal B_n
    dt: jnp.ndarray               # control period [s]
    tracking: TrackingGains
    adaptation: AdaptationGains
    basis: Any                    # pytree with __call__(x, E) -> (n, m, k)
    theta0: jnp.ndarray           # (k,) initial theta_hat
    theta_prior: jnp.ndarray      # (k,) target of the -lambda damping (defaults to theta0)
    config: AdaptationConfig = AdaptationConfig()


@struct.dataclass
class ControllerState:
    adaptation: AdaptationState
    v_prev: jnp.ndarray      # (n,) last measured velocity
    u_prev: jnp.ndarray      # (m,) last input (held over the last interval)
    H_prev: jnp.ndarray      # (n, k) regressor of the last interval
    H_filt: jnp.ndarray      # (n, k) low-pass filtered regressor
    y_filt: jnp.ndarray      # (n,) low-pass filtered residual
    started: jnp.ndarray     # () bool: a previous step exists, so the last interval can be measured
    filter_ready: jnp.ndarray  # () bool: the low-pass filters hold a measured interval


@struct.dataclass
class ControlInfo:
    s: jnp.ndarray           # (n,) tracking error
    y: jnp.ndarray           # (n,) residual used by the prediction term
    theta: jnp.ndarray       # (k,) theta_hat used for u
    Gamma: jnp.ndarray       # (k, k) Gamma at the start of the step (pairs with theta)
    phi: jnp.ndarray         # (n, m, k)
    phi_theta: jnp.ndarray   # (n, m) Phi theta_hat
    singular: jnp.ndarray    # () bool: the singular-value floor was active
    saturated: jnp.ndarray   # () bool: an input limit clipped u
    gamma_bounded: jnp.ndarray  # () bool: the Gamma bound was active (or Gamma escaped)


def make_controller(A, B, dt, basis, k_d, gamma0, Q, R, lam, theta0=None, theta_prior=None, *,
                    law="full", gamma_sign=-1, discretisation="exact", adapt=True, gamma_max=jnp.inf,
                    u_min=-jnp.inf, u_max=jnp.inf, sigma_floor=1e-3, lpf_alpha=1.0) -> ControllerParams:
    """Build ControllerParams; scalars or vectors for gamma0/Q/R mean their diagonal."""
    n_theta = basis.shape[-1] if theta0 is None else len(theta0)

    theta0 = jnp.zeros(n_theta) if theta0 is None else jnp.asarray(theta0, jnp.float32)
    theta_prior = theta0 if theta_prior is None else jnp.asarray(theta_prior, jnp.float32)
    n = A.shape[0]
    return ControllerParams(
        A=jnp.asarray(A, jnp.float32), B=jnp.asarray(B, jnp.float32), dt=jnp.asarray(dt, jnp.float32),
        tracking=TrackingGains(k_d=jnp.broadcast_to(jnp.asarray(k_d, jnp.float32), (n,)),
                               u_min=jnp.asarray(u_min, jnp.float32), u_max=jnp.asarray(u_max, jnp.float32),
                               sigma_floor=jnp.asarray(sigma_floor, jnp.float32),
                               lpf_alpha=jnp.asarray(lpf_alpha, jnp.float32)),
        adaptation=AdaptationGains(gamma0=as_matrix(gamma0, n_theta), Q=as_matrix(Q, n_theta), R=as_matrix(R, n),
                                   lam=jnp.asarray(lam, jnp.float32), gamma_max=jnp.asarray(gamma_max, jnp.float32)),
        basis=basis, theta0=theta0, theta_prior=theta_prior,
        config=AdaptationConfig(law=law, gamma_sign=int(gamma_sign), discretisation=discretisation, enabled=adapt),
    )


def init_controller(params: ControllerParams) -> ControllerState:
    n, m = params.B.shape
    k = params.theta0.shape[0]
    return ControllerState(adaptation=init_adaptation(params.theta0, params.adaptation),
                           v_prev=jnp.zeros(n), u_prev=jnp.zeros(m), H_prev=jnp.zeros((n, k)),
                           H_filt=jnp.zeros((n, k)), y_filt=jnp.zeros(n), started=jnp.asarray(False),
                           filter_ready=jnp.asarray(False))


def control(params: ControllerParams, state: ControllerState, v, features, v_ref, v_ref_dot):
    """One control step of Algorithm 2. Returns (u, new_state, ControlInfo)."""
    phi = params.basis(v, features)
    # Residual of the last interval [k-1, k], paired with that interval's regressor.
    y_raw = interval_residual(state.v_prev, v, state.u_prev, params.A, params.B, params.dt)
    alpha = params.tracking.lpf_alpha
    # The filters start at the first measured interval (step 1); before it there is no measurement.
    y_filt = jnp.where(state.filter_ready, low_pass(state.y_filt, y_raw, alpha), y_raw)
    H_filt = jnp.where(state.filter_ready, low_pass(state.H_filt, state.H_prev, alpha), state.H_prev)
    measured = state.started.astype(v.dtype)
    y_filt, H_filt = measured * y_filt, measured * H_filt
    H_pred, y = H_filt, y_filt

    s = tracking_error(v, v_ref)
    theta = state.adaptation.theta
    B_hat = params.B + control_matrix_correction(phi, theta)
    u, singular = tracking_control(params.A, B_hat, params.tracking.k_d, s, v_ref, v_ref_dot,
                                   params.tracking.sigma_floor)
    u_clipped = jnp.clip(u, params.tracking.u_min, params.tracking.u_max)
    saturated = jnp.any(u_clipped != u)
    H_track = regressor(phi, u_clipped)

    adaptation = adaptation_step(state.adaptation, H_pred, y, H_track, s, params.dt, params.adaptation,
                                 params.config, params.theta_prior)
    new_state = ControllerState(adaptation=adaptation, v_prev=v, u_prev=u_clipped, H_prev=H_track,
                                H_filt=H_filt, y_filt=y_filt, started=jnp.asarray(True),
                                filter_ready=state.started)
    info = ControlInfo(s=s, y=y, theta=theta, Gamma=state.adaptation.Gamma, phi=phi,
                       phi_theta=B_hat - params.B, singular=singular, saturated=saturated,
                       gamma_bounded=adaptation.bounded)
    return u_clipped, new_state, info
