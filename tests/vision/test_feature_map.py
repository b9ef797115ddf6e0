import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.terrain import features_under_robot
from magic_jax.vision import feature_map as fm


def _feature_images(n=3, h=30, w=40, d=8, seed=0):
    return [np.random.default_rng(seed + i).standard_normal((h, w, d)).astype(np.float32) for i in range(n)]


def test_paper_tiling_4_by_6():
    f = _feature_images(1)[0]
    tiled = np.asarray(fm.tile_feature_image(f, (120, 240)))
    assert tiled.shape == (120, 240, 8)
    for i in range(4):
        for j in range(6):
            np.testing.assert_array_equal(tiled[30 * i:30 * (i + 1), 40 * j:40 * (j + 1)], f)


def test_build_from_region_layout():
    imgs = _feature_images(3)
    layout = np.array([[0, 1, 2], [2, 1, 0]])  # 2 x 3 regions of 60 x 80 cells
    m = np.asarray(fm.build_feature_map(imgs, layout))
    assert m.shape == (120, 240, 8)
    for (i, j) in [(0, 0), (59, 79), (0, 80), (70, 5), (119, 239), (65, 170)]:
        terrain = layout[i // 60, j // 80]
        np.testing.assert_array_equal(m[i, j], imgs[terrain][i % 30, j % 40])
    # the same map from a dict, a stacked array, or a per-cell layout
    per_cell = np.repeat(np.repeat(layout, 60, axis=0), 80, axis=1)
    np.testing.assert_array_equal(np.asarray(fm.build_feature_map(dict(enumerate(imgs)), per_cell)), m)
    np.testing.assert_array_equal(np.asarray(fm.build_feature_map(np.stack(imgs), layout)), m)


def test_irregular_layout_and_other_map_size():
    imgs = _feature_images(2, h=5, w=7, d=3)
    layout = np.array([[0, 1, 1, 0, 1]])  # 5 regions over 13 columns: nearest-region assignment
    m = np.asarray(fm.build_feature_map(imgs, layout, map_shape=(9, 13)))
    assert m.shape == (9, 13, 3)
    for j in range(13):
        np.testing.assert_array_equal(m[4, j], imgs[layout[0, j * 5 // 13]][4 % 5, j % 7])


def test_bad_layouts():
    imgs = _feature_images(2)
    with pytest.raises(ValueError, match="terrain ids"):
        fm.build_feature_map(imgs, np.array([[0, 2]]))
    with pytest.raises(ValueError, match="integer"):
        fm.build_feature_map(imgs, np.array([[0.0, 1.0]]))
    with pytest.raises(ValueError, match="same shape"):
        fm.build_feature_map([imgs[0], imgs[1][:10]], np.array([[0, 1]]))


def test_projection_commutes_with_the_lookup():
    """Gathering the precomputed first layer equals applying the layer to the gathered features."""
    rng = np.random.default_rng(0)
    m = fm.build_feature_map(_feature_images(3, d=384), np.array([[0, 1], [2, 0]]))
    w = jnp.asarray(rng.standard_normal((384, 200)) / 20, jnp.float32)
    b = jnp.asarray(rng.standard_normal(200), jnp.float32)
    projected = fm.project_feature_map(m, w, b)
    assert projected.shape == (120, 240, 200)
    lookup = jax.jit(jax.vmap(lambda fmap, p: features_under_robot(fmap, p, 0.1, jnp.zeros(2), 0.3),
                              in_axes=(None, 0)))
    poses = jnp.asarray(rng.uniform([0, 0, -3], [24, 12, 3], (32, 3)), jnp.float32)
    via_map = lookup(projected, poses)
    via_features = jnp.einsum("nd,dk->nk", lookup(m, poses), w, precision="highest") + b
    np.testing.assert_allclose(via_map, via_features, atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="weight"):
        fm.project_feature_map(m, w[:10])
    with pytest.raises(ValueError, match="bias"):
        fm.project_feature_map(m, w, b[:3])
