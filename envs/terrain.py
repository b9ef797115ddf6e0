"""The terrain of a simulated world: the map pytree, its geometry, and the features under the vehicle.

Used by the analytic world (`envs.tracked_analytic`) and the MJX world (`envs.mjx_tracked`); the images
and encoders that make the features live in `magic_jax.vision`.

Map convention: cell (row, col) covers world x in [ox + col * c, ox + (col + 1) * c) and
y in [oy + row * c, oy + (row + 1) * c), with origin (ox, oy) and cell size c in metres: x runs along
columns, y along rows (row 0 at the smallest y; ``imshow(..., origin="lower")`` draws it the right
way up). The heading psi is measured from +x towards +y; the vehicle's left is psi + 90 degrees.
Positions off the map read the nearest border cell, or, with ``wrap``, the map repeats periodically.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class TerrainMap:
    """Terrain ids and features per cell, and the physical parameter of each terrain (B = eta B_n)."""

    terrain_ids: jnp.ndarray   # (Hm, Wm) int32
    features: jnp.ndarray      # (Hm, Wm, p) features per cell
    eta: jnp.ndarray           # (n_terrains,) B scaling per terrain id
    cell_size: jnp.ndarray = 1.0             # [m]
    origin: jnp.ndarray = struct.field(default_factory=lambda: jnp.zeros(2))  # [m] corner of cell (0, 0)


def uniform_terrain(eta: float = 1.0, feature_dim: int = 1, size_m: float = 1000.0) -> TerrainMap:
    """One terrain everywhere (a single cell covering a large square centred at 0)."""
    return TerrainMap(terrain_ids=jnp.zeros((1, 1), jnp.int32), features=jnp.ones((1, 1, feature_dim)),
                      eta=jnp.array([eta], jnp.float32), cell_size=jnp.asarray(size_m, jnp.float32),
                      origin=jnp.full(2, -size_m / 2))


def block_layout(shape=(120, 240), blocks=(4, 6), n_terrains: int = 3, key=None) -> jnp.ndarray:
    """Terrain ids on a grid of rectangular blocks: (r + c) mod n_terrains, or random per block given a key.

    The default 4 x 6 blocks of 30 x 40 cells match the 4 x 6 tiling of feature images in `sec:simulation`.
    """
    rows, cols = shape
    br, bc = blocks
    if rows % br or cols % bc:
        raise ValueError(f"map shape {shape} must be divisible by blocks {blocks}")
    if key is None:
        ids = (np.arange(br)[:, None] + np.arange(bc)[None, :]) % n_terrains   # integers: NumPy, nothing to compile
        return jnp.asarray(np.repeat(np.repeat(ids, rows // br, axis=0), cols // bc, axis=1).astype(np.int32))
    ids = jax.random.randint(key, (br, bc), 0, n_terrains)
    return jnp.repeat(jnp.repeat(ids, rows // br, axis=0), cols // bc, axis=1).astype(jnp.int32)


def one_hot_features(terrain_ids: jnp.ndarray, n_terrains: int) -> jnp.ndarray:
    """Per-cell one-hot terrain features (Hm, Wm, n_terrains): the simplest 'encoder', for tests and baselines."""
    return jax.nn.one_hot(terrain_ids, n_terrains, dtype=jnp.float32)


def relayout(terrain: TerrainMap, ids: jnp.ndarray, tiles: jnp.ndarray) -> TerrainMap:
    """The map with new terrain ids per cell and the features that go with them: each terrain's feature image
    ``tiles[k]`` (h, w, p) tiled over the map, as `magic_jax.vision.feature_map.build_feature_map` lays them
    out. Pure and jit-able, so a per-seed randomisation can redraw the layout."""
    H, W = ids.shape
    rows = jnp.arange(H) % tiles.shape[1]
    cols = jnp.arange(W) % tiles.shape[2]
    return terrain.replace(terrain_ids=ids.astype(jnp.int32), features=tiles[ids, rows[:, None], cols[None, :]])


def cell_centres(terrain: TerrainMap) -> jnp.ndarray:
    """(Hm, Wm, 2) world x, y of every cell's centre (the map convention above)."""
    H, W = terrain.terrain_ids.shape
    x = terrain.origin[0] + (jnp.arange(W) + 0.5) * terrain.cell_size
    y = terrain.origin[1] + (jnp.arange(H) + 0.5) * terrain.cell_size
    return jnp.stack(jnp.meshgrid(x, y), axis=-1)


# ------------------------------------------------------------------------------------------ geometry

def cell_index(map_shape: tuple[int, int], xy: jax.Array, cell_size, origin) -> tuple[jax.Array, jax.Array]:
    """(row, col) of the cell under world point(s) xy (..., 2), clipped to the map."""
    xy = jnp.asarray(xy)
    origin = jnp.asarray(origin, xy.dtype)
    col = jnp.floor((xy[..., 0] - origin[0]) / cell_size).astype(jnp.int32)
    row = jnp.floor((xy[..., 1] - origin[1]) / cell_size).astype(jnp.int32)
    return jnp.clip(row, 0, map_shape[0] - 1), jnp.clip(col, 0, map_shape[1] - 1)


def track_points(pose: jax.Array, half_track_width) -> jax.Array:
    """World points (2, 2) under the left and right tracks: position -/+ half_track_width * (-sin psi, cos psi)."""
    pose = jnp.asarray(pose)
    lateral = jnp.stack([-jnp.sin(pose[2]), jnp.cos(pose[2])])
    return jnp.stack([pose[:2] + half_track_width * lateral, pose[:2] - half_track_width * lateral])


def features_under_robot(feature_map: jax.Array, pose: jax.Array, cell_size, origin, half_track_width) -> jax.Array:
    """The terrain representation E: mean of the cells under the left and right tracks (xi_f,).

    Args:
      feature_map: (H, W, xi_f), e.g. from `magic_jax.vision.feature_map.build_feature_map`.
      pose: (p_x, p_y, psi) in metres and radians (module docstring for the convention).
      cell_size: metres per cell; origin: world (x, y) of the corner of cell (0, 0).
      half_track_width: lateral offset of each sampled point from the vehicle centre, metres.
    """
    rows, cols = cell_index(feature_map.shape[:2], track_points(pose, half_track_width), cell_size, origin)
    return 0.5 * (feature_map[rows[0], cols[0]] + feature_map[rows[1], cols[1]])


def map_position(terrain: TerrainMap, xy: jnp.ndarray, wrap: bool) -> jnp.ndarray:
    """xy itself, or (``wrap``) xy folded onto the map so the terrain repeats periodically."""
    if not wrap:
        return xy
    size = jnp.array(terrain.terrain_ids.shape[::-1], jnp.float32) * terrain.cell_size
    return terrain.origin + jnp.mod(xy - terrain.origin, size)


def terrain_under(terrain: TerrainMap, xy: jnp.ndarray, wrap: bool = False) -> jnp.ndarray:
    """Terrain id of the cell containing xy (off-map positions read the border cell unless ``wrap``)."""
    rc = cell_index(terrain.terrain_ids.shape, map_position(terrain, xy, wrap), terrain.cell_size, terrain.origin)
    return terrain.terrain_ids[rc]


def features_under_tracks(terrain: TerrainMap, pose, half_track_width, wrap: bool = False):
    """Mean of the features of the cells under the left and right tracks (`sec:offline_training_hardware`)."""
    pose = jnp.concatenate([map_position(terrain, pose[:2], wrap), pose[2:]])
    return features_under_robot(terrain.features, pose, terrain.cell_size, terrain.origin, half_track_width)
