"""Composite adaptation of theta_hat and its gain Gamma (`eq:adapt_law`, `eq:adapt_law_new`).

Continuous laws (H = [Phi_1 u, ..., Phi_ntheta u], M = H^T R^-1 H, sign = gamma_sign):

    theta_dot = -lambda (theta - theta_prior) - Gamma H^T R^-1 (H theta - y) + Gamma H^T s
    full     (`eq:adapt_law_new`): Gamma_dot = -2 lambda Gamma + Q + sign * Gamma M Gamma
    diagonal (`eq:adapt_law`):     gamma_i_dot = -2 lambda gamma_i + q_i + sign * gamma_i^2 M_ii

sign = -1 is the Kalman-Bucy form (Gamma stays bounded); sign = +1 is Theorem 1 as typeset, a
Riccati equation with finite escape time whenever the quadratic term beats 2 lambda Gamma + Q: it is
supported and can be bounded by ``gamma_max``.

The damping pulls theta_hat towards ``theta_prior`` (the paper writes -lambda theta_hat, i.e. a prior of 0).
We use the controller's initial value theta_0 as the prior by default: 0 for the constant basis (identical
to the paper) and theta_r for the DNN basis, whose training regularises towards theta_r; damping a DNN's
theta towards 0 would slowly switch the learned model off.

Two discretisations at the control period dt:

* ``euler``: forward Euler of the continuous law. With the paper's gains at 20 Hz it is unstable
  (dt * |Gamma M| > 2 once Gamma has grown), which the tests demonstrate.
* ``exact``: a predict/update (Kalman) form. Predict integrates the linear part exactly
  (theta relaxes by exp(-lambda dt), Gamma by exp(-2 lambda dt) plus the integral of Q). Update applies
  the quadratic term through its exact solution for a constant M over dt, Gamma+ = (Gamma-^-1 - sign dt M)^-1
  (Joseph form for sign = -1, scalar form per entry for the diagonal law), and the prediction term of theta
  implicitly with the prior gain, theta+ = theta- + (I + dt Gamma- M)^-1 dt Gamma- H^T R^-1 (y - H theta-),
  which for the full law with the Kalman sign is exactly the Kalman measurement update (for the other
  combinations it is an O(dt)-consistent, unconditionally stable step). The tracking term uses the posterior
  gain: theta+ += dt Gamma+ H^T s. Every step is O(dt)-consistent with the continuous law.

  "Exact" is per sub-step: each part is solved exactly for inputs (H, y, s) frozen over the period, but the
  parts are applied one after the other (a splitting) and the inputs do vary, so overall the scheme is first
  order, like Euler: its local error falls 4x and its global error 2x when dt halves
  (``tests/test_adaptation.py``). What it buys is not accuracy but, at any dt, stability and positivity: with the
  Kalman sign Gamma stays symmetric positive definite (diagonal law: gamma+ = gamma / (1 + dt gamma M_ii) > 0;
  Euler's gamma (1 - dt gamma M_ii) turns negative once dt gamma M_ii > 1), and the implicit prediction term
  moves theta towards the data's fit without overshoot (Euler overshoots once dt |Gamma M| > 2 and diverges).
  With the + sign the update keeps Gamma positive definite until the Riccati escape, which it flags; a step so close
  to the escape that the computed Gamma+ is not positive definite (float32 rounding of its huge eigenvalue) is
  flagged as the escape too.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

LAWS = ("diagonal", "full")
DISCRETISATIONS = ("exact", "euler")


@struct.dataclass
class AdaptationConfig:
    """Which law, which sign of the quadratic term, which discretisation (static: not traced), and whether
    theta_hat and Gamma adapt at all (``enabled``, traced).

    ``enabled`` is a leaf, a boolean scalar switched by a `jax.lax.cond` (``adaptation_step``): a controller that
    holds its theta (PD, the held DNN Phi) and one that adapts are then one compiled closed loop, not two. The
    control-matrix projection (`magic_jax.control.project_control_matrix`) is switched the same way, by whether
    AdaptationGains.projection_rho is finite.
    """

    law: str = struct.field(pytree_node=False, default="full")
    gamma_sign: int = struct.field(pytree_node=False, default=-1)
    discretisation: str = struct.field(pytree_node=False, default="exact")
    enabled: jnp.ndarray = True   # () bool


@struct.dataclass
class AdaptationGains:
    """Gains of the adaptation law; all leaves, so sweeps vmap over them."""

    gamma0: jnp.ndarray  # (k, k) initial Gamma, symmetric positive definite (diagonal for the diagonal law)
    Q: jnp.ndarray       # (k, k) symmetric positive definite
    R: jnp.ndarray       # (n, n) symmetric positive definite
    lam: jnp.ndarray     # () damping lambda >= 0
    gamma_max: jnp.ndarray = jnp.inf  # () bound on Gamma's eigenvalues (inf: unbounded)
    # rho of the control-matrix projection (`project_theta`; inf: no projection)
    projection_rho: jnp.ndarray = jnp.inf


@struct.dataclass
class AdaptationState:
    theta: jnp.ndarray     # (k,)
    Gamma: jnp.ndarray     # (k, k)
    bounded: jnp.ndarray   # () bool: the Gamma bound was active at the last step (or Gamma escaped)


def as_float(x) -> jnp.ndarray:
    """x as an array of JAX's default float dtype: float32, or float64 under ``jax_enable_x64``.

    The one dtype rule of the controller: every gain and state is cast to the default float, so float32 stays
    the default and, with x64 on, a float64 check of a result runs in float64 throughout.
    """
    return jnp.asarray(x, dtype=jnp.result_type(float))


def init_adaptation(theta0: jnp.ndarray, gains: AdaptationGains) -> AdaptationState:
    return AdaptationState(theta=as_float(theta0), Gamma=as_float(gains.gamma0), bounded=jnp.asarray(False))


def information_matrix(H: jnp.ndarray, R: jnp.ndarray) -> jnp.ndarray:
    """M = H^T R^-1 H, the measurement information of one regressor (k, k)."""
    return H.T @ jnp.linalg.solve(R, H)


def theta_rate(theta, Gamma, H_pred, y, H_track, s, gains: AdaptationGains, theta_prior):
    """theta_dot of `eq:adapt_law_new_a` (and of `eq:adapt_law` when Gamma is diagonal): damping - predict + track."""
    damping = -gains.lam * (theta - theta_prior)
    predict = Gamma @ (H_pred.T @ jnp.linalg.solve(gains.R, H_pred @ theta - y))
    track = Gamma @ (H_track.T @ s)
    return damping - predict + track


def gamma_rate(Gamma, H_pred, gains: AdaptationGains, config: AdaptationConfig):
    """Gamma_dot of `eq:adapt_law_new_b` (full) or of `eq:adapt_law` (diagonal), with the configured sign."""
    M = information_matrix(H_pred, gains.R)
    if config.law == "full":
        return -2.0 * gains.lam * Gamma + gains.Q + config.gamma_sign * Gamma @ M @ Gamma
    gamma = jnp.diag(Gamma)
    rate = -2.0 * gains.lam * gamma + jnp.diag(gains.Q) + config.gamma_sign * gamma**2 * jnp.diag(M)
    return jnp.diag(rate)


def bound_gamma(Gamma, gamma_max, law: str):
    """Project Gamma so its eigenvalues are <= gamma_max; returns (Gamma, bound_was_active)."""
    finite = jnp.all(jnp.isfinite(Gamma))
    if law == "diagonal":
        g = jnp.diag(Gamma)
        g = jnp.where(jnp.isfinite(g), g, jnp.inf)
        clipped = jnp.minimum(g, gamma_max)
        return jnp.diag(clipped), jnp.any(g > gamma_max)
    sym = 0.5 * (Gamma + Gamma.T)

    def project(sym):
        safe = jnp.where(finite, sym, jnp.eye(sym.shape[0]))
        w, V = jnp.linalg.eigh(safe)
        active = jnp.any(w > gamma_max) | ~finite
        projected = jnp.where(finite, (V * jnp.minimum(w, gamma_max)) @ V.T, gamma_max * jnp.eye(sym.shape[0]))
        return jnp.where(active, projected, sym), active  # reconstruct only when the bound bites

    # Unbounded (gamma_max = inf): skip the eigendecomposition. gamma_max is not batched over seeds, so
    # under vmap this stays a real branch.
    return jax.lax.cond(jnp.isfinite(gamma_max), project, lambda sym: (sym, jnp.asarray(False)), sym)


def euler_step(state: AdaptationState, H_pred, y, H_track, s, dt, gains, config, theta_prior) -> AdaptationState:
    """Forward Euler of the continuous law over one control period."""
    theta_dot = theta_rate(state.theta, state.Gamma, H_pred, y, H_track, s, gains, theta_prior)
    Gamma = state.Gamma + dt * gamma_rate(state.Gamma, H_pred, gains, config)
    Gamma, bounded = bound_gamma(Gamma, gains.gamma_max, config.law)
    return AdaptationState(theta=state.theta + dt * theta_dot, Gamma=Gamma, bounded=bounded)


def _forgetting_integral(lam, dt):
    """int_0^dt exp(-2 lam t) dt, equal to dt at lam = 0.

    Where 2 lam dt < 1e-20 the integral is dt to that relative accuracy, and the closed form would underflow
    (for float32 lam ~ 1e-37 it gave 0, dropping Q from the step), so dt is used there.
    """
    forgets = 2.0 * lam * dt > 1e-20
    safe = jnp.where(forgets, lam, 1.0)
    return jnp.where(forgets, -jnp.expm1(-2.0 * safe * dt) / (2.0 * safe), dt)


def predict_step(theta, Gamma, dt, gains: AdaptationGains, theta_prior):
    """Exact solution of the linear part over dt: theta relaxes to the prior, Gamma gains the integral of Q."""
    decay = jnp.exp(-gains.lam * dt)
    theta = theta_prior + decay * (theta - theta_prior)
    Gamma = decay**2 * Gamma + _forgetting_integral(gains.lam, dt) * gains.Q
    return theta, Gamma


def gamma_measurement_update(Gamma, H, dt, gains: AdaptationGains, config: AdaptationConfig):
    """Exact solution of Gamma_dot = sign Gamma M Gamma over dt for constant M; returns (Gamma+, escaped)."""
    R_d = gains.R / dt
    if config.law == "diagonal":
        gamma = jnp.diag(Gamma)
        c = dt * jnp.diag(information_matrix(H, gains.R))
        denom = 1.0 - config.gamma_sign * gamma * c
        escaped = jnp.any(denom <= 0.0)
        return jnp.diag(jnp.where(denom > 0.0, gamma / jnp.where(denom > 0.0, denom, 1.0), jnp.inf)), escaped
    if config.gamma_sign < 0:
        # Kalman measurement update in Joseph form.
        S = H @ Gamma @ H.T + R_d
        K = jnp.linalg.solve(S, H @ Gamma).T
        I_KH = jnp.eye(Gamma.shape[0]) - K @ H
        Gamma = I_KH @ Gamma @ I_KH.T + K @ R_d @ K.T
        return 0.5 * (Gamma + Gamma.T), jnp.asarray(False)
    W = R_d - H @ Gamma @ H.T
    escaped = jnp.min(jnp.linalg.eigvalsh(0.5 * (W + W.T))) <= 0.0
    grown = Gamma + Gamma @ H.T @ jnp.linalg.solve(W, H @ Gamma)
    grown = 0.5 * (grown + grown.T)
    # Next to the escape (W nearly singular) Gamma+ has an eigenvalue near 1 / lambda_min(W), and its rounding (eps
    # times that) swamps the small eigenvalues: the computed Gamma+ can come out indefinite. A property test found
    # lambda_min(W) = 7.8e-7 against R_d's 0.58: eigenvalues -0.25 and 0.13 in float32 where the exact ones are
    # 0.0099 and 0.018. Such a step cannot be told from the escape in this precision, and is taken as it.
    escaped = escaped | (jnp.min(jnp.linalg.eigvalsh(grown)) <= 0.0)
    grown = jnp.where(escaped, jnp.inf * jnp.ones_like(Gamma), grown)
    return grown, escaped


def exact_step(state: AdaptationState, H_pred, y, H_track, s, dt, gains, config, theta_prior) -> AdaptationState:
    """Predict/update discretisation of the composite law (see the module docstring)."""
    theta_m, Gamma_m = predict_step(state.theta, state.Gamma, dt, gains, theta_prior)
    M_d = dt * information_matrix(H_pred, gains.R)
    k = theta_m.shape[0]
    innovation = dt * (H_pred.T @ jnp.linalg.solve(gains.R, y - H_pred @ theta_m))
    theta_p = theta_m + jnp.linalg.solve(jnp.eye(k) + Gamma_m @ M_d, Gamma_m @ innovation)
    Gamma_p, escaped = gamma_measurement_update(Gamma_m, H_pred, dt, gains, config)
    Gamma_p, bounded = bound_gamma(Gamma_p, gains.gamma_max, config.law)
    theta_p = theta_p + dt * Gamma_p @ (H_track.T @ s)
    return AdaptationState(theta=theta_p, Gamma=Gamma_p, bounded=bounded | escaped)


def project_theta(theta, Gamma, S, radius, iterations: int = 60):
    """Projection of theta onto Theta = {t : ||S t|| <= radius} in the metric of Gamma^-1:
    argmin_{t in Theta} (t - theta)^T Gamma^-1 (t - theta), for any (r, k) matrix S (Theta is a convex cylinder
    when S has a null space).

    The discrete form of the parameter projection of adaptive control (e.g. Ioannou & Sun, Robust Adaptive
    Control, the gradient algorithm with projection): for any theta* in Theta, ||t - theta*||_{Gamma^-1} <=
    ||theta - theta*||_{Gamma^-1} (projection onto a convex set is non-expansive in its own metric), so the
    Lyapunov function theta_tilde^T Gamma^-1 theta_tilde is never increased by it when the truth lies in Theta,
    and inside Theta nothing changes.

    KKT: t = (I + mu Gamma S^T S)^-1 theta with mu >= 0. With S Gamma S^T = V diag(g) V^T and q = V^T S theta,
    S t = V (q / (1 + mu g)) and t = theta - mu Gamma S^T V (q / (1 + mu g)); mu is the root of ||S t(mu)|| =
    radius, found by bisection (``iterations`` halvings of [0, mu_max]; ||S t(mu)|| falls monotonically in mu).
    """
    z0 = S @ theta
    outside = jnp.sum(z0**2) > radius**2

    def project(theta):
        G = S @ Gamma @ S.T
        g, V = jnp.linalg.eigh(0.5 * (G + G.T))
        g = jnp.maximum(g, 1e-30 * jnp.maximum(jnp.max(g), 1e-30))
        q = V.T @ z0
        norm2 = lambda mu: jnp.sum((q / (1.0 + mu * g)) ** 2)  # noqa: E731
        # ||S t(mu)|| <= ||q|| / (1 + mu g_min), which is the radius at mu_max.
        hi0 = jnp.maximum((jnp.linalg.norm(q) / radius - 1.0) / g[0], 0.0)

        def halve(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            big = norm2(mid) > radius**2
            return jnp.where(big, mid, lo), jnp.where(big, hi, mid)

        _, mu = jax.lax.fori_loop(0, iterations, halve, (jnp.zeros_like(hi0), hi0))
        return theta - mu * (Gamma @ (S.T @ (V @ (q / (1.0 + mu * g)))))

    return jax.lax.cond(outside, project, lambda theta: theta, theta)


def control_matrix_projection_scale(B_n, phi):
    """S with S theta = vec(B_n^-1 Phi theta) (row-major), shape (n m, k): the set ||S theta|| <= rho of
    `project_theta` is {theta : ||B_n^-1 Phi(x, E) theta||_F <= rho}.

    Inside it B_hat = B_n (I + B_n^-1 Phi theta) has sigma_min(B_hat) >= (1 - rho) sigma_min(B_n) (Weyl, with
    ||.||_2 <= ||.||_F): for rho < 1 the estimated control matrix of that step cannot be singular, whatever the
    basis; every B = eta B_n with |eta - 1| <= rho / sqrt(n) lies inside. Needs a square, invertible B_n.
    """
    n, m = B_n.shape
    return jnp.kron(jnp.linalg.inv(B_n), jnp.eye(m)) @ phi.reshape(n * m, phi.shape[-1])


def adaptation_step(state: AdaptationState, H_pred, y, H_track, s, dt, gains: AdaptationGains,
                    config: AdaptationConfig, theta_prior) -> AdaptationState:
    """One control period of composite adaptation in the configured law, sign and discretisation.

    Args:
      H_pred, y: regressor and measured residual of the last interval (prediction term).
      H_track, s: regressor of the current input and the tracking error (tracking term).
    """
    step = exact_step if config.discretisation == "exact" else euler_step

    def adapt(state):
        new = step(state, H_pred, y, H_track, s, dt, gains, config, theta_prior)
        return jax.tree.map(lambda n, o: jnp.asarray(n, o.dtype), new, state)   # the state's dtypes (a cond's)

    # disabled (PD, a held theta): the state as it was. The flag is not batched over seeds, so under vmap this
    # stays a real branch.
    return jax.lax.cond(jnp.asarray(config.enabled, bool), adapt, lambda state: state, state)
