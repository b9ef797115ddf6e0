"""Terrain map (envs.terrain): cell geometry, the features under the tracks, wrapping, layouts."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import terrain as tr


def _feature_images(n=3, h=30, w=40, d=8, seed=0):
    return [np.random.default_rng(seed + i).standard_normal((h, w, d)).astype(np.float32) for i in range(n)]


def _ramp_map(h=120, w=240):
    """Cell (r, c) holds the features (r, c): lookups can be read back as indices."""
    r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return jnp.asarray(np.stack([r, c], -1).astype(np.float32))


def test_features_under_robot_convention():
    m = _ramp_map()
    cell, origin, half = 0.1, (-1.0, -2.0), 0.3
    # at x = 1.05, y = 2.05 the vehicle is in cell (row 40, col 20); heading +x: left is +y (3 rows up)
    pose = jnp.array([1.05, 2.05, 0.0])
    np.testing.assert_allclose(tr.track_points(pose, half), [[1.05, 2.35], [1.05, 1.75]], atol=1e-6)
    np.testing.assert_allclose(tr.features_under_robot(m, pose, cell, origin, half), [40.0, 20.0])
    rows, cols = tr.cell_index(m.shape[:2], tr.track_points(pose, half), cell, origin)
    np.testing.assert_array_equal(rows, [43, 37])
    np.testing.assert_array_equal(cols, [20, 20])
    # heading +y: left is -x, i.e. the two cells are in the same row, columns 20 -/+ 3
    pose = jnp.array([1.05, 2.05, np.pi / 2])
    rows, cols = tr.cell_index(m.shape[:2], tr.track_points(pose, half), cell, origin)
    np.testing.assert_array_equal(rows, [40, 40])
    np.testing.assert_array_equal(cols, [17, 23])


def test_features_under_robot_is_the_mean_of_two_cells_and_clips():
    m = jnp.asarray(_feature_images(1, h=120, w=240, d=5)[0])
    pose = jnp.array([2.0, 3.0, 0.7])
    left, right = tr.track_points(pose, 0.25)
    expect = 0.5 * (m[int(left[1] // 0.1), int(left[0] // 0.1)] + m[int(right[1] // 0.1), int(right[0] // 0.1)])
    np.testing.assert_allclose(tr.features_under_robot(m, pose, 0.1, (0.0, 0.0), 0.25), expect, atol=1e-6)
    far = tr.features_under_robot(m, jnp.array([-50.0, 100.0, 0.0]), 0.1, (0.0, 0.0), 0.25)
    np.testing.assert_allclose(far, m[119, 0], atol=1e-6)  # off the map: nearest border cell


def test_jit_and_vmap_over_poses():
    m = jnp.asarray(_feature_images(1, h=120, w=240, d=5)[0])
    poses = jnp.asarray(np.random.default_rng(0).uniform([0, 0, -3], [24, 12, 3], (64, 3)), jnp.float32)
    f = jax.jit(jax.vmap(lambda p: tr.features_under_robot(m, p, 0.1, jnp.zeros(2), 0.2)))
    out = f(poses)
    assert out.shape == (64, 5)
    np.testing.assert_allclose(out[7], tr.features_under_robot(m, poses[7], 0.1, jnp.zeros(2), 0.2), atol=1e-6)


def test_terrain_under_reads_the_cell_and_clips_or_wraps():
    ids = jnp.asarray(np.arange(12).reshape(3, 4), jnp.int32)
    t = tr.TerrainMap(terrain_ids=ids, features=tr.one_hot_features(ids, 12), eta=jnp.ones(12),
                      cell_size=jnp.float32(0.5), origin=jnp.array([1.0, -1.0]))
    assert int(tr.terrain_under(t, jnp.array([1.6, -0.4]))) == 5            # row 1, col 1
    assert int(tr.terrain_under(t, jnp.array([100.0, 100.0]))) == 11        # off the map: border cell
    assert int(tr.terrain_under(t, jnp.array([-0.9, -0.9]))) == 0
    # wrapped: the map (2 m x 1.5 m) repeats, so x + 2 m and y - 1.5 m read the same cell
    assert int(tr.terrain_under(t, jnp.array([1.6 + 2.0, -0.4 - 1.5]), wrap=True)) == 5
    np.testing.assert_allclose(tr.map_position(t, jnp.array([3.6, -1.9]), wrap=True), [1.6, -0.4], atol=1e-6)
    xy = jnp.array([3.6, -1.9])
    assert tr.map_position(t, xy, wrap=False) is xy


def test_features_under_tracks_is_the_lookup_on_the_folded_pose():
    ids = tr.block_layout((12, 24), (2, 3), 3)
    t = tr.TerrainMap(terrain_ids=ids, features=jnp.asarray(_feature_images(1, 12, 24, 5)[0]), eta=jnp.ones(3),
                      cell_size=jnp.float32(0.25), origin=jnp.zeros(2))
    pose = jnp.array([2.3, 1.1, 0.4])
    expect = tr.features_under_robot(t.features, pose, t.cell_size, t.origin, 0.25)
    np.testing.assert_allclose(tr.features_under_tracks(t, pose, 0.25), expect)
    shifted = pose + jnp.array([6.0, -3.0, 0.0])                         # one map period in x and in y
    np.testing.assert_allclose(tr.features_under_tracks(t, shifted, 0.25, wrap=True), expect, atol=1e-5)


def test_uniform_terrain_block_layout_and_one_hot():
    u = tr.uniform_terrain(eta=0.6, feature_dim=3)
    assert u.features.shape == (1, 1, 3) and float(u.eta[0]) == pytest.approx(0.6)
    assert int(tr.terrain_under(u, jnp.array([499.0, -499.0]))) == 0
    ids = tr.block_layout()                                              # the paper's 4 x 6 blocks of 30 x 40
    assert ids.shape == (120, 240) and ids.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(ids[::30, ::40]), (np.arange(4)[:, None] + np.arange(6)) % 3)
    rand = tr.block_layout(key=jax.random.key(0))
    assert set(np.unique(np.asarray(rand))) <= {0, 1, 2}
    with pytest.raises(ValueError, match="divisible"):
        tr.block_layout((121, 240))
    oh = tr.one_hot_features(ids, 3)
    assert oh.shape == (120, 240, 3)
    np.testing.assert_array_equal(np.asarray(oh.argmax(-1)), np.asarray(ids))


def test_both_worlds_use_this_module():
    """The analytic and MJX worlds share one terrain geometry; vision keeps images and encoders only."""
    import envs.mjx_tracked as mjx_tracked
    import envs.tracked_analytic as analytic
    import magic_jax.vision as vision
    from magic_jax.vision import feature_map

    assert analytic.TerrainMap is tr.TerrainMap and analytic.features_under_tracks is tr.features_under_tracks
    assert mjx_tracked.features_under_robot is tr.features_under_robot and mjx_tracked.cell_index is tr.cell_index
    for name in ("cell_index", "features_under_robot", "track_points"):
        assert not hasattr(feature_map, name) and not hasattr(vision, name)


def test_relayout_gives_each_cell_its_terrains_tiled_features():
    import jax.numpy as jnp
    import numpy as np

    from envs.terrain import TerrainMap, cell_centres, relayout

    tiles = jnp.arange(2 * 3 * 2 * 1, dtype=jnp.float32).reshape(2, 3, 2, 1)   # (K, h, w, p)
    t = TerrainMap(terrain_ids=jnp.zeros((4, 5), jnp.int32), features=jnp.zeros((4, 5, 1)), eta=jnp.ones(2),
                   cell_size=jnp.float32(0.5), origin=jnp.array([-1.0, -1.0]))
    xy = cell_centres(t)
    np.testing.assert_allclose(xy[0, 0], [-0.75, -0.75]) and np.testing.assert_allclose(xy[3, 4], [1.25, 0.75])
    ids = (xy[..., 0] >= 0).astype(jnp.int32)
    out = relayout(t, ids, tiles)
    np.testing.assert_array_equal(out.terrain_ids, ids)
    for r in range(4):
        for c in range(5):
            assert out.features[r, c, 0] == tiles[ids[r, c], r % 3, c % 2, 0]
