"""The MLP basis Phi^w(x, E) of `fig:dnn_architecture` and its spectral normalisation (`line:specnorm`).

The network takes [x, E] (body velocity and terrain features), normalised by statistics that are part
of the model, passes it through two hidden layers (200 units each in the paper) with a 1-Lipschitz
activation, and outputs n * m * n_theta numbers reshaped to (n, m, n_theta) (16 = 2 x 2 x 4 for the
tracked vehicle). ``MLPBasis`` is a pytree with the same ``__call__(x, E) -> (n, m, n_theta)`` as
``magic_jax.basis.ConstantBasis``, so the controller uses either unchanged.

Lipschitz bound: after every optimiser step each kernel W_i is rescaled so that its largest singular
value is at most ``bound`` (computed exactly from the eigenvalues of the smaller Gram matrix). With
1-Lipschitz activations the network is then ``bound ** depth``-Lipschitz in its *normalised* input;
in the raw input (x, E) the constant is multiplied by 1 / min(std), since normalisation divides by std.
"""
from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
from flax import struct

# Activations allowed in the hidden layers: each is 1-Lipschitz (|f'| <= 1), so the spectral bound on
# the kernels bounds the network's Lipschitz constant. GELU/SiLU are excluded (max slope ~1.1).
ACTIVATIONS = {
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "elu": jax.nn.elu,
    "softplus": jax.nn.softplus,
}


class MLP(nn.Module):
    """Fully connected network: Dense -> act -> ... -> Dense (linear output)."""

    hidden: Sequence[int]
    out_dim: int
    activation: str = "relu"

    @nn.compact
    def __call__(self, z: jnp.ndarray) -> jnp.ndarray:
        act = ACTIVATIONS[self.activation]
        for i, width in enumerate(self.hidden):
            z = act(nn.Dense(width, name=f"dense_{i}")(z))
        return nn.Dense(self.out_dim, name=f"dense_{len(self.hidden)}")(z)


@struct.dataclass
class MLPBasis:
    """Phi^w(x, E) -> (n, m, n_theta) as an MLP on normalised [x, E]; a pytree whose leaves are the
    flax parameters and the input-normalisation statistics (architecture fields are static)."""

    params: dict
    x_mean: jnp.ndarray   # (x_dim,)
    x_std: jnp.ndarray    # (x_dim,)
    e_mean: jnp.ndarray   # (feature_dim,)
    e_std: jnp.ndarray    # (feature_dim,)
    n: int = struct.field(pytree_node=False, default=2)
    m: int = struct.field(pytree_node=False, default=2)
    n_theta: int = struct.field(pytree_node=False, default=4)
    hidden: tuple = struct.field(pytree_node=False, default=(200, 200))
    activation: str = struct.field(pytree_node=False, default="relu")

    @property
    def module(self) -> MLP:
        return MLP(hidden=tuple(self.hidden), out_dim=self.n * self.m * self.n_theta, activation=self.activation)

    @property
    def x_dim(self) -> int:
        return int(self.x_mean.shape[-1])

    @property
    def feature_dim(self) -> int:
        return int(self.e_mean.shape[-1])

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.n, self.m, self.n_theta)

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        """Phi(x, E); leading batch dimensions of x and features are kept: (..., n, m, n_theta)."""
        z = jnp.concatenate([(x - self.x_mean) / self.x_std, (features - self.e_mean) / self.e_std], axis=-1)
        out = self.module.apply({"params": self.params}, z)
        return out.reshape(out.shape[:-1] + (self.n, self.m, self.n_theta))


@struct.dataclass
class FirstLayerTableBasis:
    """An ``MLPBasis`` whose first layer's feature part is precomputed per cell of the terrain feature map
    (`first_layer_table`): the features it reads are T = ((f - e_mean) / e_std) W1_E + b1 (hidden[0] numbers per
    cell, W1_E the first kernel's feature rows), so

        Phi(x, E_T) = MLP's output with its first hidden layer act(((x - x_mean) / x_std) W1_x + E_T).

    The first layer is affine in the features, so where the world's E is a mean of cells with weights that sum to 1
    (the two tracks), E_T is the same mean of the cells' T: the same Phi as the MLP on E, rounded differently (the
    sums run in another order). It drops the first layer's matrix multiply over the x_dim + feature_dim inputs and
    the input concatenation for a gather of hidden[0] numbers per cell (issue 14's candidate: the features are fixed
    per cell). Opt-in (``experiments.bench_rollout --phi dnn_table``); no experiment uses it. On an H200 the closed
    loop ran no faster with it (BENCHMARKS.md, fourteenth session): the gather writes as many numbers per seed as the
    matrix multiply did."""

    mlp: MLPBasis   # the network whose first layer's feature rows the table holds (they are not read here)

    @property
    def feature_dim(self) -> int:
        return int(self.mlp.hidden[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.mlp.shape

    def __call__(self, x: jnp.ndarray, features: jnp.ndarray) -> jnp.ndarray:
        mlp = self.mlp
        act = ACTIVATIONS[mlp.activation]
        xn = (x - mlp.x_mean) / mlp.x_std
        w1x = mlp.params["dense_0"]["kernel"][:mlp.x_dim]
        # x_dim (2) terms written out: a product over 2 inputs is an elementwise chain, not a matrix multiply
        z = features
        for i in range(mlp.x_dim):
            z = z + xn[..., i:i + 1] * w1x[i]
        z = act(z)
        for i in range(1, len(mlp.hidden) + 1):
            layer = mlp.params[f"dense_{i}"]
            z = jnp.dot(z, layer["kernel"]) + layer["bias"]
            if i < len(mlp.hidden):
                z = act(z)
        return z.reshape(z.shape[:-1] + mlp.shape)


def first_layer_table(basis: MLPBasis, feature_map: jnp.ndarray):
    """(``FirstLayerTableBasis``, the table T (..., hidden[0])) of ``basis`` on ``feature_map`` (..., feature_dim):
    T = ((f - e_mean) / e_std) W1_E + b1 per cell. Give the world T as its features (and ``hidden[0]`` as its
    feature_dim) and the controller the returned basis: the same closed loop to float32 rounding."""
    if not isinstance(basis, MLPBasis):
        raise ValueError(f"basis must be an MLPBasis, got {type(basis).__name__}")
    feature_map = jnp.asarray(feature_map, jnp.float32)
    if feature_map.shape[-1:] != (basis.feature_dim,):
        raise ValueError(f"feature_map must end in the basis's feature_dim {basis.feature_dim}, got shape "
                         f"{feature_map.shape}")
    w1, b1 = basis.params["dense_0"]["kernel"], basis.params["dense_0"]["bias"]
    table = jnp.dot((feature_map - basis.e_mean) / basis.e_std, w1[basis.x_dim:]) + b1
    return FirstLayerTableBasis(mlp=basis), table


def init_mlp_basis(
    key: jax.Array,
    *,
    n: int,
    m: int,
    n_theta: int,
    x_dim: int,
    feature_dim: int,
    hidden: Sequence[int] = (200, 200),
    activation: str = "relu",
    spectral_bound: float | None = 1.0,
    x_mean=None,
    x_std=None,
    e_mean=None,
    e_std=None,
    abstract: bool = False,
) -> MLPBasis:
    """A freshly initialised MLP basis (flax default init, then projected onto the spectral bound).

    Normalisation statistics default to mean 0, std 1 (no normalisation). ``abstract``: the weights' shapes and
    dtypes only (`jax.ShapeDtypeStruct` leaves from `jax.eval_shape`; nothing is compiled), e.g. a template that a
    checkpoint is restored into.
    """
    for name, value in (("n", n), ("m", m), ("n_theta", n_theta), ("x_dim", x_dim)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if int(feature_dim) < 0:
        raise ValueError(f"feature_dim must be >= 0, got {feature_dim}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)} (1-Lipschitz), got {activation!r}")
    hidden = tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden}")
    stats = {}
    for name, value, dim, default in (
        ("x_mean", x_mean, x_dim, 0.0), ("x_std", x_std, x_dim, 1.0),
        ("e_mean", e_mean, feature_dim, 0.0), ("e_std", e_std, feature_dim, 1.0),
    ):
        arr = jnp.asarray(np.full((dim,), default, np.float32) if value is None else value, jnp.float32)
        if arr.shape != (dim,):
            raise ValueError(f"{name} must have shape ({dim},), got {arr.shape}")
        stats[name] = arr
    for name in ("x_std", "e_std"):
        if (np.asarray(stats[name]) <= 0).any():
            raise ValueError(f"{name} must be positive")
    init = _initialiser(hidden, n * m * n_theta, activation, x_dim + feature_dim,
                        None if spectral_bound is None else float(spectral_bound))
    return MLPBasis(params=jax.eval_shape(init, key) if abstract else init(key), n=int(n), m=int(m),
                    n_theta=int(n_theta), hidden=hidden,
                    activation=activation, **stats)


@functools.lru_cache(maxsize=32)
def _initialiser(hidden: tuple, out_dim: int, activation: str, in_dim: int, spectral_bound: float | None):
    """A jitted key -> params initialiser (cached so repeated initialisations compile once)."""
    module = MLP(hidden=hidden, out_dim=out_dim, activation=activation)

    @jax.jit
    def init(key):
        params = module.init(key, jnp.zeros((in_dim,), jnp.float32))["params"]
        return params if spectral_bound is None else spectral_project(params, spectral_bound)

    return init


def normalisation_stats(x: jnp.ndarray, features: jnp.ndarray, mask: jnp.ndarray | None = None):
    """Per-dimension mean and std of x (..., x_dim) and E (..., p) over the samples where mask is true.

    A dimension with (near-)zero spread gets std 1 so normalising never divides by ~0.
    """
    def stats(a):
        a = jnp.asarray(a, jnp.float32).reshape(-1, a.shape[-1])
        w = jnp.ones(a.shape[0], jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32).reshape(-1)
        count = jnp.maximum(w.sum(), 1.0)
        mean = (w[:, None] * a).sum(0) / count
        var = (w[:, None] * (a - mean) ** 2).sum(0) / count
        std = jnp.sqrt(var)
        return mean, jnp.where(std > 1e-6, std, 1.0)

    x_mean, x_std = stats(x)
    e_mean, e_std = stats(features)
    return x_mean, x_std, e_mean, e_std


def kernel_paths(params) -> list[tuple]:
    """Paths of every weight matrix (flax 'kernel' leaves) in a parameter tree."""
    paths = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if getattr(path[-1], "key", None) == "kernel":
            paths.append(path)
    return paths


def spectral_norm(w: jnp.ndarray) -> jnp.ndarray:
    """Largest singular value of a matrix, exactly: sqrt of the top eigenvalue of the smaller Gram matrix."""
    gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
    gram = 0.5 * (gram + gram.T)
    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(gram)[-1], 0.0))


def spectral_project(params, bound: float):
    """Spectral normalisation (`line:specnorm`): W <- W * min(1, bound / ||W||_2) for every kernel W.

    The paper divides every W by its norm (norm exactly 1); this is the projection onto {||W|| <= bound}
    along the ray, which leaves kernels already inside the bound alone. Biases are not constrained.
    """
    bound = jnp.asarray(bound, jnp.float32)

    def project(path, leaf):
        if getattr(path[-1], "key", None) != "kernel":
            return leaf
        sigma = spectral_norm(leaf)
        return leaf * jnp.minimum(1.0, bound / jnp.maximum(sigma, 1e-30))

    return jax.tree_util.tree_map_with_path(project, params)


def spectral_norms(params) -> dict[str, jnp.ndarray]:
    """{layer name: largest singular value} of every kernel (for tests and logging)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if getattr(path[-1], "key", None) == "kernel":
            out["/".join(str(getattr(p, "key", p)) for p in path[:-1])] = spectral_norm(leaf)
    return out


def architecture(basis: MLPBasis) -> dict:
    """JSON-able description that, with the weights, rebuilds the basis (see `basis_from_architecture`)."""
    return {
        "type": "mlp",
        "n": basis.n,
        "m": basis.m,
        "n_theta": basis.n_theta,
        "x_dim": basis.x_dim,
        "feature_dim": basis.feature_dim,
        "hidden": list(basis.hidden),
        "activation": basis.activation,
    }


def basis_from_architecture(arch: dict, key: jax.Array | None = None, abstract: bool = False) -> MLPBasis:
    """An MLPBasis with the shapes given by `architecture` (weights from `key`, or zeros-key init; ``abstract``:
    their shapes and dtypes only, as `init_mlp_basis`)."""
    if arch.get("type") != "mlp":
        raise ValueError(f"architecture type must be 'mlp', got {arch.get('type')!r}")
    return init_mlp_basis(
        jax.random.key(0) if key is None else key,
        n=arch["n"], m=arch["m"], n_theta=arch["n_theta"], x_dim=arch["x_dim"],
        feature_dim=arch["feature_dim"], hidden=tuple(arch["hidden"]), activation=arch["activation"],
        spectral_bound=None, abstract=abstract,
    )
