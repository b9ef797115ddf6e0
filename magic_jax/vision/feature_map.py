"""Terrain feature maps for simulation (`sec:simulation`): per-terrain feature images tiled over a layout.

Each terrain's feature image (e.g. 30 x 40 x 384 from a 480 x 640 image) is tiled over the
simulated map (120 x 240 cells: 4 x 6 tiles), and a layout array says which terrain each map cell
shows. The map's geometry (cells in metres, the features under the robot) belongs to the worlds:
`envs.terrain`, whose docstring states the map convention.
"""
from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

MAP_SHAPE = (120, 240)
"""The paper's simulated map size in cells (m_s x n_s)."""


def _stack_feature_images(feature_images) -> jax.Array:
    if isinstance(feature_images, Mapping):
        ids = sorted(feature_images)
        if ids != list(range(len(ids))):
            raise ValueError(f"feature_images keys must be terrain ids 0..n-1, got {ids}")
        feature_images = [feature_images[i] for i in ids]
    if isinstance(feature_images, Sequence):
        shapes = {tuple(np.shape(f)) for f in feature_images}
        if len(shapes) != 1:
            raise ValueError(f"all feature images must have the same shape, got {sorted(shapes)}")
        feature_images = jnp.stack([jnp.asarray(f) for f in feature_images])
    stack = jnp.asarray(feature_images)
    if stack.ndim != 4:
        raise ValueError(f"expected per-terrain feature images (h, w, xi_f), got a stack of shape {stack.shape}")
    return stack


def expand_layout(layout, map_shape: tuple[int, int] = MAP_SHAPE) -> jax.Array:
    """Terrain ids per region (r, c) -> per cell (H, W), region (i * r // H, j * c // W) for cell (i, j)."""
    layout = jnp.asarray(layout)
    if layout.ndim != 2 or not jnp.issubdtype(layout.dtype, jnp.integer):
        raise ValueError(f"layout must be a 2-D integer array of terrain ids, got {layout.dtype} {layout.shape}")
    h, w = map_shape
    r, c = layout.shape
    if r > h or c > w:
        raise ValueError(f"layout {layout.shape} is finer than the map {map_shape}")
    return _expand_layout(layout, (h, w))


@functools.partial(jax.jit, static_argnums=1)
def _expand_layout(layout, map_shape):
    """Cell (i, j) <- region (i r // H, j c // W): one compiled gather (integer indexing only)."""
    (h, w), (r, c) = map_shape, layout.shape
    rows = (np.arange(h) * r) // h
    cols = (np.arange(w) * c) // w
    return layout[rows[:, None], cols[None, :]]


def tile_feature_image(feature_image, map_shape: tuple[int, int] = MAP_SHAPE) -> jax.Array:
    """Repeat one (h, w, xi_f) feature image over the map: cell (i, j) gets feature (i mod h, j mod w)."""
    f = jnp.asarray(feature_image)
    if f.ndim != 3:
        raise ValueError(f"feature image must be (h, w, xi_f), got {f.shape}")
    rows = np.arange(map_shape[0]) % f.shape[0]
    cols = np.arange(map_shape[1]) % f.shape[1]
    return f[rows[:, None], cols[None, :]]


def build_feature_map(feature_images, layout, map_shape: tuple[int, int] = MAP_SHAPE) -> jax.Array:
    """Per-cell features (H, W, xi_f) of a terrain layout (`sec:simulation`).

    Args:
      feature_images: per-terrain feature images, all (h, w, xi_f): a sequence indexed by terrain id,
        a dict {id: image}, or a stacked array (n_terrains, h, w, xi_f).
      layout: integer terrain ids, per cell (H, W) or per region (r, c) (see `expand_layout`).
      map_shape: (H, W) cells; default the paper's 120 x 240.
    Returns:
      cell (i, j) = feature image of terrain layout[i, j], tiled: its cell (i mod h, j mod w).
    """
    stack = _stack_feature_images(feature_images)
    ids = expand_layout(layout, map_shape)
    if not isinstance(ids, jax.core.Tracer):
        lo, hi = int(np.min(ids)), int(np.max(ids))
        if lo < 0 or hi >= stack.shape[0]:
            raise ValueError(f"layout has terrain ids in [{lo}, {hi}] but only {stack.shape[0]} feature images")
    return _tile_stack(stack, ids)


@jax.jit
def _tile_stack(stack, ids):
    """Cell (i, j) <- feature (i mod h, j mod w) of terrain ids[i, j]: one compiled gather."""
    rows = np.arange(ids.shape[0]) % stack.shape[1]
    cols = np.arange(ids.shape[1]) % stack.shape[2]
    return stack[ids, rows[:, None], cols[None, :]]


def project_feature_map(feature_map: jax.Array, weight: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """Apply a first affine layer to every cell once: (H, W, xi_f) @ (xi_f, k) + b -> (H, W, k).

    Because the mean of two cells commutes with an affine map, ``envs.terrain.features_under_robot`` gives
    features_under_robot(project_feature_map(F, W, b)) == features_under_robot(F) @ W + b, so a rollout
    can gather k (e.g. 200) numbers per step instead of xi_f (384). For a layer that also takes the
    velocity, split its kernel and pass only the rows acting on the features.
    """
    weight = jnp.asarray(weight)
    if weight.ndim != 2 or weight.shape[0] != feature_map.shape[-1]:
        raise ValueError(f"weight must be ({feature_map.shape[-1]}, k), got {weight.shape}")
    out = jnp.einsum("hwd,dk->hwk", feature_map, weight, precision=jax.lax.Precision.HIGHEST)
    if bias is not None:
        bias = jnp.asarray(bias)
        if bias.shape != (weight.shape[1],):
            raise ValueError(f"bias must be ({weight.shape[1]},), got {bias.shape}")
        out = out + bias
    return out
