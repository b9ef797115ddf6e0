"""The weight-free default encoder: log-chromaticity and multi-scale texture energies per patch.

Used when no DINO weights are on disk. Same contract as the ViT (`eq:rgb_vfm`): RGB in [0, 1],
(h, w, 3) -> (h // xi, w // xi, xi_f), deterministic, no parameters, jit-able.

Each xi x xi patch is described by

1. colour: mean and standard deviation of the log-chromaticities log(R/G) and log(B/G) (4 numbers),
2. contrast: standard deviation of the log-luminance log(L) (1 number),
3. texture: at `n_scales` octaves (the patch box-averaged by 1, 2, 4, ...), the log of the mean
   energy of the log-luminance's derivatives in four orientations (0, 45, 90, 135 degrees) and of
   its Laplacian (5 numbers per octave), mapped by the fixed affine (log E + 7) / 3 to about [-2, 2],

and, when `context` is on, the same vector averaged over the 3 x 3 neighbourhood of patches is
appended (DINO's features also depend on their surroundings). With 3 octaves xi_f = 2 * 20 = 40.

Why these: a uniform brightness change I -> k I (the paper's night scenario) adds log k to every
log channel, and each feature above is either a difference of logs or a statistic of zero-mean
filters of log(L), so it cancels exactly (up to `eps` and 8-bit quantisation of the dark image).
Colour and texture energy are what distinguish sand (beige, ripples), grass (green, dense thin
strokes) and ice (blue-white, smooth, sparse cracks). The ablations `log_domain=False` (same
statistics on linear intensities) and `context=False` are kept for the evidence in docs/vision.md.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from magic_jax.vision.contract import check_images

_LUMA = (0.299, 0.587, 0.114)
_ENERGY_FLOOR = 1e-6  # about the energy of 8-bit quantisation noise in log(L)
_ENERGY_CENTRE, _ENERGY_SCALE = -7.0, 3.0  # fixed affine: log-energies (about -14 .. 0) to about -2 .. 2


def _pool(x: jax.Array, k: int) -> jax.Array:
    """Mean over non-overlapping k x k blocks of (b, h, w, c); h, w multiples of k."""
    b, h, w, c = x.shape
    return x.reshape(b, h // k, k, w // k, k, c).mean(axis=(2, 4))


def _derivative_energies(lum: jax.Array) -> jax.Array:
    """Squared responses (b, h, w, 5) of d/dx, d/dy, the two diagonal derivatives and the Laplacian.

    Central differences with edge replication; the diagonal derivatives are scaled by 1/sqrt(2) so
    all four first derivatives measure the gradient component along their direction.
    """
    p = jnp.pad(lum, ((0, 0), (1, 1), (1, 1)), mode="edge")
    c = p[:, 1:-1, 1:-1]
    up, down, left, right = p[:, :-2, 1:-1], p[:, 2:, 1:-1], p[:, 1:-1, :-2], p[:, 1:-1, 2:]
    ul, ur, dl, dr = p[:, :-2, :-2], p[:, :-2, 2:], p[:, 2:, :-2], p[:, 2:, 2:]
    gx = 0.5 * (right - left)
    gy = 0.5 * (down - up)
    gd1 = (dr - ul) / (2.0 * jnp.sqrt(2.0))
    gd2 = (dl - ur) / (2.0 * jnp.sqrt(2.0))
    lap = up + down + left + right - 4.0 * c
    return jnp.stack([gx, gy, gd1, gd2, lap], axis=-1) ** 2


def _neighbourhood_mean(f: jax.Array) -> jax.Array:
    """Mean over each cell's 3 x 3 neighbourhood of a (b, h, w, c) feature image, edges replicated."""
    p = jnp.pad(f, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    h, w = f.shape[1], f.shape[2]
    return sum(p[:, i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0


def texture_features(images: jax.Array, patch_size: int = 16, n_scales: int = 3, log_domain: bool = True,
                     context: bool = True, eps: float = 1e-3) -> jax.Array:
    """(b, h, w, 3) RGB in [0, 1] -> (b, h // xi, w // xi, xi_f) log-chroma + texture-energy features.

    See the module docstring; `log_domain=False` computes the same statistics on linear values.
    """
    if patch_size % (2 ** (n_scales - 1)):
        raise ValueError(f"patch_size {patch_size} must be divisible by 2**(n_scales - 1) = {2 ** (n_scales - 1)}")
    b, h, w, _ = images.shape
    h0, w0 = h // patch_size, w // patch_size
    x = images[:, :h0 * patch_size, :w0 * patch_size].astype(jnp.float32)
    lum = jnp.einsum("bhwc,c->bhw", x, jnp.asarray(_LUMA, jnp.float32))
    if log_domain:
        logs = jnp.log(x + eps)
        lum = jnp.log(lum + eps)
        chroma = jnp.stack([logs[..., 0] - logs[..., 1], logs[..., 2] - logs[..., 1]], axis=-1)
    else:
        chroma = jnp.stack([x[..., 0] - x[..., 1], x[..., 2] - x[..., 1]], axis=-1)
    chroma_mean = _pool(chroma, patch_size)
    chroma_std = jnp.sqrt(jnp.maximum(_pool(chroma**2, patch_size) - chroma_mean**2, 0.0) + 1e-8)
    lum_mean = _pool(lum[..., None], patch_size)
    lum_std = jnp.sqrt(jnp.maximum(_pool(lum[..., None] ** 2, patch_size) - lum_mean**2, 0.0) + 1e-8)
    feats = [chroma_mean, chroma_std, lum_std]
    level = lum
    for s in range(n_scales):
        if s:
            level = _pool(level[..., None], 2)[..., 0]
        energy = _pool(_derivative_energies(level), patch_size // 2**s)
        feats.append((jnp.log(energy + _ENERGY_FLOOR) - _ENERGY_CENTRE) / _ENERGY_SCALE)
    f = jnp.concatenate(feats, axis=-1)
    if context:
        f = jnp.concatenate([f, _neighbourhood_mean(f)], axis=-1)
    return f


def texture_feature_dim(n_scales: int = 3, context: bool = True) -> int:
    """xi_f of `texture_features`: (4 colour + 1 contrast + 5 per octave), doubled with context."""
    return (5 + 5 * n_scales) * (2 if context else 1)


@functools.lru_cache(maxsize=None)
def _jitted(patch_size, n_scales, log_domain, context, eps):
    return jax.jit(functools.partial(texture_features, patch_size=patch_size, n_scales=n_scales,
                                     log_domain=log_domain, context=context, eps=eps))


@struct.dataclass
class TextureEncoder:
    """The weight-free default encoder (module docstring); every field is static configuration."""

    patch_size: int = struct.field(pytree_node=False, default=16)
    n_scales: int = struct.field(pytree_node=False, default=3)
    log_domain: bool = struct.field(pytree_node=False, default=True)
    context: bool = struct.field(pytree_node=False, default=True)
    eps: float = struct.field(pytree_node=False, default=1e-3)
    name: str = struct.field(pytree_node=False, default="texture")

    @property
    def feature_dim(self) -> int:
        return texture_feature_dim(self.n_scales, self.context)

    def __call__(self, images: jax.Array) -> jax.Array:
        x, batched = check_images(images, self.patch_size)
        out = _jitted(self.patch_size, self.n_scales, self.log_domain, self.context, self.eps)(x)
        return out if batched else out[0]
