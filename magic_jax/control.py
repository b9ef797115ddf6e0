"""The composite adaptive controller (Algorithm 2), generic over the vehicle's control law.

One code path serves every controller of the paper and every vehicle:

* nonlinear PD: ``AdaptationConfig(enabled=False)`` with theta_0 = 0 (so B_n + Phi theta = B_n);
* constant Phi (`eq:constant_phi`) with theta_0 = 0, with or without adaptation;
* any basis Phi (e.g. the DNN) with theta_0 from training, with or without adaptation.

The vehicle enters only through its law (`magic_jax.interfaces.VehicleLaw`: nominal model, tracking law,
tracking rows of the regressor, world input); the tracked vehicle's law is `magic_jax.laws.TrackedVelocityLaw`.
Per control step (Algorithm 2): evaluate Phi(x, E); form the hardware-style residual y of the last interval
with the nominal model of that interval (`eq:dyn_res_tracked_vehicle`, see `magic_jax.residual`); ask the law
for u and s given B_hat = B_n + Phi theta_hat (`eq:main_controller` for the tracked vehicle); clip u to the
input limits; then update theta_hat and Gamma (`magic_jax.adaptation`).

``info.singular`` flags the steps where the law regularised the inversion of B_hat, ``info.saturated`` those
where the input limits clipped u.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax.adaptation import (AdaptationConfig, AdaptationGains, AdaptationState, adaptation_step,
                                  as_float, control_matrix_projection_scale, init_adaptation, project_theta)
from magic_jax.basis import control_matrix_correction, regressor
from magic_jax.interfaces import Obs
from magic_jax.laws import tracked_velocity_law
from magic_jax.residual import interval_residual, low_pass


@struct.dataclass
class ControllerParams:
    law: Any                      # the vehicle's control law (magic_jax.interfaces.VehicleLaw), a pytree
    dt: jnp.ndarray               # control period [s]
    adaptation: AdaptationGains
    basis: Any                    # pytree with __call__(x, E) -> (n, m, k)
    theta0: jnp.ndarray           # (k,) initial theta_hat
    theta_prior: jnp.ndarray      # (k,) target of the -lambda damping (defaults to theta0)
    u_min: jnp.ndarray = -jnp.inf  # () or (m,) limits of the adaptive input
    u_max: jnp.ndarray = jnp.inf
    lpf_alpha: jnp.ndarray = 1.0  # residual low-pass smoothing factor (1 = unfiltered)
    config: AdaptationConfig = AdaptationConfig()


@struct.dataclass
class ControllerState:
    adaptation: AdaptationState
    x_prev: jnp.ndarray      # (n,) last measured state of the adaptive subsystem
    u_prev: jnp.ndarray      # (m,) last input (held over the last interval)
    A_prev: jnp.ndarray      # (n, n) nominal A_n of the last interval
    B_prev: jnp.ndarray      # (n, m) nominal B_n of the last interval
    H_prev: jnp.ndarray      # (n, k) regressor of the last interval
    H_filt: jnp.ndarray      # (n, k) low-pass filtered regressor
    y_filt: jnp.ndarray      # (n,) low-pass filtered residual
    started: jnp.ndarray     # () bool: a previous step exists, so the last interval can be measured
    filter_ready: jnp.ndarray  # () bool: the low-pass filters hold a measured interval


@struct.dataclass
class ControlInfo:
    s: jnp.ndarray           # (n_s,) tracking error
    y: jnp.ndarray           # (n,) residual used by the prediction term
    u: jnp.ndarray           # (m,) adaptive input after the limits
    theta: jnp.ndarray       # (k,) theta_hat used for u
    Gamma: jnp.ndarray       # (k, k) Gamma at the start of the step (pairs with theta)
    phi: jnp.ndarray         # (n, m, k)
    phi_theta: jnp.ndarray   # (n, m) Phi theta_hat
    singular: jnp.ndarray    # () bool: the law regularised the inversion of B_hat
    saturated: jnp.ndarray   # () bool: an input limit clipped u
    gamma_bounded: jnp.ndarray  # () bool: the Gamma bound was active (or Gamma escaped)


def as_matrix(x, size):
    """A scalar (times I), a vector (its diagonal) or a matrix, as a (size, size) matrix of the default float.

    Concrete values are built in NumPy (the same numbers: a product with 0 or 1, or a copy), so making a controller
    compiles nothing; traced ones (a controller made under jit) in JAX."""
    if isinstance(x, jax.core.Tracer):
        x = as_float(x)
        xp = jnp
    else:
        x = np.asarray(x).astype(jnp.result_type(float))   # as_float's dtype, cast on the host
        xp = np
    if x.ndim == 0:
        out = x * xp.eye(size, dtype=x.dtype)
    elif x.ndim == 1:
        out = xp.diag(x)
    else:
        out = x
    return jnp.asarray(out)


def make_composite_controller(law, dt, basis, gamma0, Q, R, lam, theta0=None, theta_prior=None, *,
                              law_name="full", gamma_sign=-1, discretisation="exact", adapt=True,
                              gamma_max=jnp.inf, u_min=-jnp.inf, u_max=jnp.inf, lpf_alpha=1.0,
                              projection_rho=jnp.inf) -> ControllerParams:
    """ControllerParams for any law; scalars or vectors for gamma0/Q/R mean their diagonal (R is n x n).

    ``projection_rho`` < 1 turns on the control-matrix projection (`control`): at every step theta_hat is kept in
    {theta : ||B_n^-1 Phi(x, E) theta||_F <= rho}, so B_hat never becomes singular; inf (default) turns it off.

    Every number is cast to JAX's default float (``magic_jax.adaptation.as_float``): float32, or float64 under
    ``jax_enable_x64``. The law and the basis keep their own dtypes.
    """
    n_theta = basis.shape[-1] if theta0 is None else len(theta0)
    theta0 = as_float(jnp.zeros(n_theta) if theta0 is None else theta0)
    theta_prior = theta0 if theta_prior is None else as_float(theta_prior)
    return ControllerParams(
        law=law, dt=as_float(dt),
        adaptation=AdaptationGains(gamma0=as_matrix(gamma0, n_theta), Q=as_matrix(Q, n_theta), R=as_matrix(R, law.n),
                                   lam=as_float(lam), gamma_max=as_float(gamma_max),
                                   projection_rho=as_float(projection_rho)),
        basis=basis, theta0=theta0, theta_prior=theta_prior,
        u_min=as_float(u_min), u_max=as_float(u_max),
        lpf_alpha=as_float(lpf_alpha),
        config=AdaptationConfig(law=law_name, gamma_sign=int(gamma_sign), discretisation=discretisation,
                                enabled=jnp.asarray(bool(adapt))),
    )


def make_controller(A, B, dt, basis, k_d, gamma0, Q, R, lam, theta0=None, theta_prior=None, *,
                    law="full", gamma_sign=-1, discretisation="exact", adapt=True, gamma_max=jnp.inf,
                    u_min=-jnp.inf, u_max=jnp.inf, sigma_floor=1e-3, lpf_alpha=1.0,
                    projection_rho=jnp.inf) -> ControllerParams:
    """The tracked vehicle's controller: `magic_jax.laws.TrackedVelocityLaw` (A_n, B_n, K) with composite
    adaptation. ``law`` names the adaptation law (``"full"`` `eq:adapt_law_new` or ``"diagonal"`` `eq:adapt_law`)."""
    return make_composite_controller(
        tracked_velocity_law(A, B, k_d, sigma_floor), dt, basis, gamma0, Q, R, lam, theta0, theta_prior,
        law_name=law, gamma_sign=gamma_sign, discretisation=discretisation, adapt=adapt, gamma_max=gamma_max,
        u_min=u_min, u_max=u_max, lpf_alpha=lpf_alpha, projection_rho=projection_rho)


def init_controller(params: ControllerParams) -> ControllerState:
    n, m = params.law.n, params.law.m
    k = params.theta0.shape[0]
    return ControllerState(adaptation=init_adaptation(params.theta0, params.adaptation),
                           x_prev=jnp.zeros(n), u_prev=jnp.zeros(m), A_prev=jnp.zeros((n, n)),
                           B_prev=jnp.zeros((n, m)), H_prev=jnp.zeros((n, k)),
                           H_filt=jnp.zeros((n, k)), y_filt=jnp.zeros(n), started=jnp.asarray(False),
                           filter_ready=jnp.asarray(False))


def project_control_matrix(params: ControllerParams, state: ControllerState, phi, B_n) -> ControllerState:
    """The control-matrix projection (docs/choices.md, "never worse than constant Phi"): before B_hat is used,
    theta_hat is projected (`magic_jax.adaptation.project_theta`, metric Gamma^-1) onto this step's convex set
    {theta : ||B_n^-1 Phi(x_k, E_k) theta||_F <= rho}, so sigma_min(B_hat) >= (1 - rho) sigma_min(B_n) at every
    step. On where ``projection_rho`` is finite and the controller adapts, by a `jax.lax.cond` on those leaves (not
    batched over seeds, so a real branch): controllers with and without it are one compiled loop, and sweeps can
    vary rho. A law whose B_n is not square has no projection (validation refuses a finite rho for it)."""
    n, m = B_n.shape
    if n != m:
        return state
    rho = params.adaptation.projection_rho

    def project(a):
        S = control_matrix_projection_scale(B_n, phi)
        theta = project_theta(a.theta, a.Gamma, S, rho)
        return a.replace(theta=theta.astype(a.theta.dtype))

    on = jnp.asarray(params.config.enabled, bool) & jnp.isfinite(rho)
    return state.replace(adaptation=jax.lax.cond(on, project, lambda a: a, state.adaptation))


def control(params: ControllerParams, state: ControllerState, obs: Obs, ref):
    """One control step of Algorithm 2 for observation ``obs`` and reference sample ``ref``.

    Returns (u_world, new_state, ControlInfo): u_world is what the world receives (``law.world_input``).
    """
    law = params.law
    x = obs.x
    phi = params.basis(x, obs.features)
    # Residual of the last interval [k-1, k] with that interval's nominal model, paired with its regressor.
    y_raw = interval_residual(state.x_prev, x, state.u_prev, state.A_prev, state.B_prev, params.dt)
    alpha = params.lpf_alpha
    # The filters start at the first measured interval (step 1); before it there is no measurement.
    y_filt = jnp.where(state.filter_ready, low_pass(state.y_filt, y_raw, alpha), y_raw)
    H_filt = jnp.where(state.filter_ready, low_pass(state.H_filt, state.H_prev, alpha), state.H_prev)
    measured = state.started.astype(x.dtype)
    y_filt, H_filt = measured * y_filt, measured * H_filt
    H_pred, y = H_filt, y_filt

    A_n, B_n = law.nominal(obs)
    state = project_control_matrix(params, state, phi, B_n)
    theta = state.adaptation.theta
    B_hat = B_n + control_matrix_correction(phi, theta)
    u, s, singular = law.control(obs, ref, B_hat)
    u_clipped = jnp.clip(u, params.u_min, params.u_max)
    saturated = jnp.any(u_clipped != u)
    H = regressor(phi, u_clipped)
    H_track = law.tracking_regressor(phi, u_clipped)

    adaptation = adaptation_step(state.adaptation, H_pred, y, H_track, s, params.dt, params.adaptation,
                                 params.config, params.theta_prior)
    # The state keeps the dtypes ``init_controller`` gave it (the default float), whatever the law's or the
    # world's dtype, so a float32 law or world still closes the loop under x64 (a scan carry cannot change dtype).
    keep = lambda new, old: jnp.asarray(new, old.dtype)  # noqa: E731
    adaptation = jax.tree.map(keep, adaptation, state.adaptation)
    new_state = ControllerState(adaptation=adaptation, x_prev=keep(x, state.x_prev),
                                u_prev=keep(u_clipped, state.u_prev), A_prev=keep(A_n, state.A_prev),
                                B_prev=keep(B_n, state.B_prev), H_prev=keep(H, state.H_prev),
                                H_filt=keep(H_filt, state.H_filt), y_filt=keep(y_filt, state.y_filt),
                                started=jnp.asarray(True), filter_ready=state.started)
    info = ControlInfo(s=s, y=y, u=u_clipped, theta=theta, Gamma=state.adaptation.Gamma, phi=phi,
                       phi_theta=B_hat - B_n, singular=singular, saturated=saturated,
                       gamma_bounded=adaptation.bounded)
    return law.world_input(obs, ref, u_clipped), new_state, info

