"""Vehicle control laws behind the `magic_jax.interfaces.VehicleLaw` contract.

``TrackedVelocityLaw`` is the tracked vehicle's velocity law `eq:main_controller` on x = v = (v_x^B, omega)
with the constant nominal model of `eq:dynamicsAB`:

    s = v - v_ref                                          (`eq:s_definition`)
    u = -(B_n + Phi theta_hat)^-1 [K s + A_n v_ref - v_ref_dot]   (`eq:main_controller`)

B_n + Phi theta_hat can become singular. The inverse is applied through its SVD with the singular values
floored at ``sigma_floor`` (sign and direction kept), so u stays finite, and the step is flagged.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax.interfaces import ConstantNominal, Obs


def tracking_error(v, v_ref):
    """s = v - v_ref of `eq:s_definition`."""
    return v - v_ref


def regularised_solve(B_hat, r, sigma_floor):
    """x with B_hat x ~= r through the SVD of B_hat, singular values floored at sigma_floor.

    x = V diag(1 / max(sigma_i, sigma_floor)) U^T r. Returns (x, floor_active). Equal to solve(B_hat, r)
    whenever every singular value exceeds the floor. A 2 x 2 B_hat (the tracked vehicle) takes the closed
    form of ``_regularised_solve_2x2``, the same x without a LAPACK call per matrix (the CPU closed loop
    runs about 20 % faster at 40 and 1024 seeds, BENCHMARKS.md); any other shape goes through ``jnp.linalg.svd``.
    """
    if B_hat.shape == (2, 2):
        return _regularised_solve_2x2(B_hat, r, sigma_floor)
    U, sig, Vt = jnp.linalg.svd(B_hat, full_matrices=False)
    floored = jnp.maximum(sig, sigma_floor)
    x = Vt.T @ ((U.T @ r) / floored)
    return x, jnp.min(sig) < sigma_floor


def _rotation(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _regularised_solve_2x2(M, r, sigma_floor):
    """``regularised_solve`` for a 2 x 2 matrix by its closed-form SVD (`floored_svd_2x2`):
    x = Rot(theta)^T diag(1 / s1, 1 / s2) Rot(phi)^T r with the singular values floored."""
    inv1, inv2, phi, theta, floored = floored_svd_2x2(M[0, 0], M[0, 1], M[1, 0], M[1, 1], sigma_floor)
    x = _rotation(theta).T @ (jnp.stack([inv1, inv2]) * (_rotation(phi).T @ r))
    return x, floored


def floored_svd_2x2(a, b, c, d, sigma_floor):
    """The closed-form SVD of M = [[a, b], [c, d]] = Rot(phi) diag(s1, s2) Rot(theta), elementwise in its arguments
    (scalars, or per-seed vectors as in `envs.tracked_fused`): (1 / max(s1, floor), sign(s2) / max(|s2|, floor),
    phi, theta, whether the floor acts).

    Split M = [[E, -H], [H, E]] + [[F, G], [G, -F]] (a scaled rotation plus a scaled reflection) with
    Q = |(E, H)|, R = |(F, G)|, alpha = atan2(H, E), beta = atan2(G, F); then s1 = Q + R >= 0 and the signed
    s2 = Q - R (|s2| is the second singular value), phi = (alpha + beta) / 2, theta = (alpha - beta) / 2.
    s2 is computed as det(M) / s1 (equal, since Q^2 - R^2 = det M), which keeps its relative accuracy when
    s2 << s1 instead of cancelling in Q - R (for diag(1e3, 1.2e-3) the solve gives 583.3, not 573.4). No
    division by a small singular value, so M = 0 is as well defined as in the SVD.
    """
    E, F, G, H = (a + d) / 2, (a - d) / 2, (b + c) / 2, (c - b) / 2
    Q, R = jnp.hypot(E, H), jnp.hypot(F, G)
    alpha, beta = jnp.arctan2(H, E), jnp.arctan2(G, F)
    s1 = Q + R
    positive = s1 > 0
    safe = jnp.where(positive, s1, 1.0)
    s2 = jnp.where(positive, (a / safe) * d - (b / safe) * c, 0.0)   # det / s1 without overflowing a * d
    sign2 = jnp.where(s2 < 0, -1.0, 1.0).astype(s2.dtype)
    inv1, inv2 = 1.0 / jnp.maximum(s1, sigma_floor), sign2 / jnp.maximum(jnp.abs(s2), sigma_floor)
    return inv1, inv2, (alpha + beta) / 2, (alpha - beta) / 2, jnp.minimum(s1, jnp.abs(s2)) < sigma_floor


def tracking_control(A, B_hat, k_d, s, v_ref, v_ref_dot, sigma_floor):
    """u = -(B_n + Phi theta_hat)^-1 [K s + A v_ref - v_ref_dot] of `eq:main_controller`."""
    r = k_d * s + A @ v_ref - v_ref_dot
    u, singular = regularised_solve(B_hat, r, sigma_floor)
    return -u, singular


@struct.dataclass
class TrackedVelocityLaw(ConstantNominal):
    """`eq:main_controller` on x = v with the constant nominal model (A_n, B_n) of `eq:dynamicsAB` (its fields
    A, B and their nominal model come from `magic_jax.interfaces.ConstantNominal`)."""

    k_d: jnp.ndarray                 # (n,) diagonal of K = diag(k_dx, k_domega)
    sigma_floor: jnp.ndarray = 1e-3  # floor on the singular values of B_n + Phi theta_hat

    def control(self, obs: Obs, ref, B_hat):
        s = tracking_error(obs.v, ref.v)
        u, singular = tracking_control(self.A, B_hat, self.k_d, s, ref.v, ref.v_dot, self.sigma_floor)
        return u, s, singular

    def validate(self) -> None:
        from magic_jax.validation import array, check_positive, check_scalar, check_shape

        A = array("law.A", self.A)
        B = array("law.B", self.B)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"law.A must be square (n, n), got shape {A.shape}")
        n = A.shape[0]
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"law.B must have shape (n={n}, m), got {B.shape}")
        check_shape("law.k_d", self.k_d, (n,))
        check_positive("law.k_d", self.k_d)
        check_positive("law.sigma_floor", check_scalar("law.sigma_floor", self.sigma_floor))


def tracked_velocity_law(A, B, k_d, sigma_floor=1e-3) -> TrackedVelocityLaw:
    """``TrackedVelocityLaw`` in JAX's default float, float32 or float64 under x64 (k_d a scalar or one gain per
    row of A)."""
    n = np.shape(A)[0]
    f = jnp.result_type(float)
    return TrackedVelocityLaw(A=jnp.asarray(A, f), B=jnp.asarray(B, f), k_d=jnp.broadcast_to(jnp.asarray(k_d, f), (n,)),
                              sigma_floor=jnp.asarray(sigma_floor, f))
