"""Basis functions Phi(x, E) -> (n, m, n_theta) and the regressor H = [Phi_1 u, ..., Phi_ntheta u].

A basis is any pytree with ``__call__(x, E) -> (n, m, n_theta)``; the controller and the training code
only ever call it, so sweeps can vmap over its leaves. Here: the constant basis of `eq:constant_phi`, a
fixed-matrix basis for tests, the terrain-oracle basis, and two wrappers of a learned basis that the paper does
not have (docs/choices.md, "never worse than constant Phi"): ``AugmentedBasis`` [Phi_a, Phi_b] and
``WhitenedBasis`` Phi T. The MLP basis lives in `magic_jax.networks`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def regressor(phi: jnp.ndarray, u: jnp.ndarray) -> jnp.ndarray:
    """H = [Phi_1 u, ..., Phi_ntheta u], shape (n, n_theta), so (Phi theta) u = H theta (`eq:adapt_law_new`)."""
    return jnp.einsum("nmk,m->nk", phi, u)


def control_matrix_correction(phi: jnp.ndarray, theta: jnp.ndarray) -> jnp.ndarray:
    """Phi theta = sum_i theta_i Phi_i, shape (n, m) (`Eq:Phidef`)."""
    return jnp.einsum("nmk,k->nm", phi, theta)


@struct.dataclass
class ConstantBasis:
    """A basis that ignores (x, E): Phi is a fixed (n, m, n_theta) array."""

    matrices: jnp.ndarray  # (n, m, n_theta)

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        del x, features
        return self.matrices

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.matrices.shape)


def constant_phi(n: int = 2, m: int = 2) -> ConstantBasis:
    """The constant basis of `eq:constant_phi`: one unit matrix per entry of the (n, m) control matrix.

    Phi_i has a single 1 at entry (i // m, i % m), so Phi theta = theta reshaped row-major to (n, m)
    and theta = vec(B - B_n) is the control-matrix error itself (n_theta = n * m).
    """
    return ConstantBasis(matrices=jnp.asarray(np.eye(n * m).reshape(n, m, n * m)))   # NumPy: nothing to compile


@struct.dataclass
class FeatureLinearBasis:
    """Phi(x, E) = sum_j E_j C_j: a basis linear in the terrain features (a transparent stand-in for the DNN).

    With one-hot terrain features and C_j = the control-matrix error of terrain j split into n_theta
    components, theta = 1 reproduces the terrain's true B exactly; tests and the baseline evaluation use it
    as an "oracle" basis.
    """

    matrices: jnp.ndarray  # (p, n, m, n_theta)

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        del x
        return jnp.einsum("p,pnmk->nmk", features, self.matrices)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.matrices.shape[1:])


def constant_as_feature_linear(basis: ConstantBasis, feature_dim: int) -> FeatureLinearBasis:
    """A ConstantBasis written as a FeatureLinearBasis on ``feature_dim`` features, C_j = Phi for every j:
    Phi(x, E) = (sum_j E_j) Phi.

    This equals the constant basis bit for bit wherever the features are one-hot terrain ids or the mean of two
    of them (the tracked vehicle's two tracks, the car's two axles) and Phi's entries are exact in the product's
    precision, as `constant_phi`'s 0s and 1s are even in TF32 or bfloat16: each product E_j Phi is then exact
    (E_j in {0, 1/2, 1}) and so is their sum. Constant Phi then has the terrain-oracle basis's class and shapes,
    so the two run in one compiled closed loop (``experiments.harness.constant_on_ceiling_world``). Elsewhere (learned
    features) it is a different basis."""
    if not isinstance(basis, ConstantBasis):
        raise ValueError(f"basis must be a ConstantBasis, got {type(basis).__name__}")
    if int(feature_dim) < 1:
        raise ValueError(f"feature_dim must be >= 1, got {feature_dim}")
    m = np.asarray(basis.matrices)
    return FeatureLinearBasis(matrices=jnp.asarray(np.broadcast_to(m, (int(feature_dim),) + m.shape)))


def terrain_oracle_basis(B_n: jnp.ndarray, eta: jnp.ndarray) -> FeatureLinearBasis:
    """FeatureLinearBasis for one-hot features and B = eta_j B_n: Phi_i(E) = sum_j E_j (eta_j - 1) B_n[i] e_i."""
    return FeatureLinearBasis(matrices=_oracle_matrices(jnp.asarray(eta), jnp.asarray(B_n)))


@jax.jit
def _oracle_matrices(eta, B_n):
    """The matrices of `terrain_oracle_basis`, in one compiled program."""
    return _spread_over_theta((eta - 1.0)[:, None, None] * B_n[None])


@struct.dataclass
class AugmentedBasis:
    """Phi_aug(x, E) = [Phi_a(x, E), Phi_b(x, E)], concatenated along theta (n_theta = k_a + k_b).

    With theta = [theta_a, theta_b], Phi_aug theta = Phi_a theta_a + Phi_b theta_b: the set of representable
    control matrices is the sum of the two bases' sets. With Phi_b the constant basis of `eq:constant_phi`,
    every B is representable (as with constant Phi), and theta = [theta_a, 0] is exactly the Phi_a controller.
    """

    first: object
    second: object

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        return jnp.concatenate([self.first(x, features), self.second(x, features)], axis=-1)

    @property
    def shape(self) -> tuple[int, int, int]:
        n, m, ka = self.first.shape
        return (n, m, ka + self.second.shape[-1])

    @property
    def feature_dim(self) -> int:
        return self.first.feature_dim


@struct.dataclass
class WhitenedBasis:
    """Phi_w(x, E) = Phi(x, E) T for an invertible (k, k) ``transform`` T: theta = T theta_w.

    A change of theta coordinates: Phi_w theta_w = Phi (T theta_w), so the set of representable B is unchanged and
    B_hat is the same at theta = T theta_w. With T from ``whitening_transform`` the regressor's directions carry
    equal information over the training data, so isotropic Gamma_0 and Q treat them alike.
    """

    base: object
    transform: jnp.ndarray  # (k, k)

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        # HIGHEST: full float32 products on every backend (a GPU's default may use TF32), so T = I gives Phi exactly
        return jnp.einsum("nmk,kj->nmj", self.base(x, features), self.transform,
                          precision=jax.lax.Precision.HIGHEST)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.base.shape)

    @property
    def feature_dim(self) -> int:
        return self.base.feature_dim

    def to_whitened(self, theta: jnp.ndarray) -> jnp.ndarray:
        """theta_w = T^-1 theta: the whitened coordinates of the base basis's theta."""
        return jnp.linalg.solve(self.transform, theta)


def regressor_information(basis, x: jnp.ndarray, features: jnp.ndarray, u: jnp.ndarray,
                          chunk: int = 4096) -> jnp.ndarray:
    """F = mean_i H_i^T H_i over samples (x_i, E_i, u_i), H_i = regressor(Phi(x_i, E_i), u_i): (k, k).

    (theta - theta')^T F (theta - theta') is the mean square of the change (Phi (theta - theta')) u of the
    predicted residual over the samples. Rows are flattened: x (N, n_x), features (N, p), u (N, m).
    """
    x, features, u = (jnp.reshape(a, (-1, a.shape[-1])) for a in (x, features, u))
    if not x.shape[0] == features.shape[0] == u.shape[0] or x.shape[0] == 0:
        raise ValueError(f"x, features and u need the same number (> 0) of rows; got {x.shape[0]}, "
                         f"{features.shape[0]}, {u.shape[0]}")

    @jax.jit
    def gram(x, e, u):
        H = jax.vmap(lambda x, e, u: regressor(basis(x, e), u))(x, e, u)
        return jnp.einsum("bnk,bnj->kj", H, H)

    total = 0.0
    for i in range(0, x.shape[0], chunk):
        total = total + gram(x[i:i + chunk], features[i:i + chunk], u[i:i + chunk])
    return total / x.shape[0]


def whitening_transform(F: jnp.ndarray, scale: float = 1.0, ridge: float = 1e-6) -> jnp.ndarray:
    """T = scale (F + ridge tr(F)/k I)^-1/2, symmetric: T^T F T = scale^2 I up to the ridge.

    ``scale``^2 is the information each whitened direction carries; `experiments.gains` sets it to the mean
    information of one constant-Phi direction on the same data, so gains designed for constant Phi transfer.
    The ridge keeps T finite when F is singular (a direction the data never excites).
    """
    F = 0.5 * (F + F.T)
    k = F.shape[0]
    w, V = jnp.linalg.eigh(F + ridge * jnp.trace(F) / k * jnp.eye(k))
    if not bool(jnp.all(w > 0)):
        raise ValueError("the regressor information F is not positive definite; the basis or the data is degenerate")
    return scale * (V / jnp.sqrt(w)) @ V.T


def feature_linear_from_matrices(C: jnp.ndarray) -> FeatureLinearBasis:
    """FeatureLinearBasis with Phi(E) 1 = sum_j E_j C_j for per-feature control-matrix errors C (p, n, m): entry
    (a, b) of C_j goes to component a m + b of theta, so theta = 1 gives the C's and theta = 0 gives B_n."""
    C = jnp.asarray(C)
    if C.ndim != 3:
        raise ValueError(f"C must be per-feature control-matrix errors (p, n, m), got shape {C.shape}")
    return FeatureLinearBasis(matrices=_spread_jitted(C))


def _spread_over_theta(C):
    """(p, n, m) -> (p, n, m, n m): entry (a, b) of each C_j on theta component a m + b (products with 0 and 1)."""
    p, n, m = C.shape
    units = jnp.eye(n * m).reshape(n, m, n * m)     # a constant of the jitted program; promotes C as before
    return C[..., None] * units[None]


_spread_jitted = jax.jit(_spread_over_theta)


def fit_feature_control_matrices(E, u, y) -> jnp.ndarray:
    """Least-squares C (p, n, m) of y_i = sum_j E_ij C_j u_i over samples (E (N, p), u (N, m), y (N, n)).

    With one-hot terrain features E this is one control-matrix error per terrain, fitted from logged runs: the
    ceiling of `experiments.mjx_slopes` (a basis that knows which terrain it is on and its best constant B there).
    """
    E, u, y = (np.asarray(a, np.float64).reshape(-1, np.shape(a)[-1]) for a in (E, u, y))
    if not E.shape[0] == u.shape[0] == y.shape[0]:
        raise ValueError(f"E, u and y need the same number of rows; got {E.shape[0]}, {u.shape[0]}, {y.shape[0]}")
    p, m, n = E.shape[1], u.shape[1], y.shape[1]
    Z = (E[:, :, None] * u[:, None, :]).reshape(-1, p * m)      # row i: kron(E_i, u_i)
    sol, *_ = np.linalg.lstsq(Z, y, rcond=None)                   # (p m, n)
    return jnp.asarray(sol.reshape(p, m, n).transpose(0, 2, 1), jnp.float32)
