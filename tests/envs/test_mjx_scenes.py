"""Scenes: slope geometry, placement on the ground, terrain images and features; slopes physics in MuJoCo C."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import mjx_scenes
from envs.mjx_scenes import IMAGE_SHAPE, TERRAINS, flat_scene, slopes_scene, surface_height, terrain_image
from envs.mjx_tracked import MjxTrackedWorld, _quat2mat, native_rollout
from magic_jax.vision import encoders
from magic_jax.vision import terrain_images as ti


@pytest.fixture(scope="module")
def slopes():
    return MjxTrackedWorld(slopes_scene())


def test_slopes_form_a_continuous_convex_row(slopes):
    s = slopes.scene
    assert s.planes.shape == (2, 4) and s.model.npair == 16          # one pair per wheel and slope
    x = np.linspace(-2, 14, 161)
    z = surface_height(s.planes, np.stack([x, np.zeros_like(x)], -1))
    assert np.all(np.diff(z, 2) >= -1e-12)                            # convex profile, no step
    assert z[np.argmin(np.abs(x - 6.0))] == pytest.approx(0.0, abs=1e-9)     # crease at x = 6 m, height 0
    assert z[-1] == pytest.approx(8.0 * np.tan(np.radians(5.0)), rel=1e-6)
    zy = surface_height(s.planes, np.array([[2.0, 1.0]]))
    assert zy[0] == pytest.approx(np.tan(np.radians(12.0)), rel=1e-6)     # cross-slope rises toward +y
    # terrain along x: flagstone before the crease, gravel after
    cols = ((np.array([1.0, 5.5, 6.5, 11.0]) - s.origin[0]) / s.cell_size).astype(int)
    assert [s.terrain_names[i] for i in s.terrain_map[0, cols]] == ["flagstone", "flagstone", "gravel", "gravel"]


def test_equal_grades_share_a_plane_and_decreasing_grades_raise():
    s = slopes_scene(grades_deg=(3.0, 3.0))
    assert s.planes.shape == (1, 4) and s.model.npair == 8
    with pytest.raises(ValueError, match="must not decrease"):
        slopes_scene(grades_deg=(5.0, 0.0))
    with pytest.raises(ValueError, match="one entry per slope"):
        slopes_scene(grades_deg=(0.0,))


@pytest.mark.parametrize("pose", [(-1.0, 0.0, 0.0), (3.0, 1.0, 2.5), (9.0, -0.5, -1.2)])
def test_reset_places_every_wheel_on_the_slope(slopes, pose):
    qpos = np.asarray(slopes.initial_qpos(jnp.asarray(pose, jnp.float32)), np.float64)
    m = slopes.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    wheels = {int(c.geom2) for c in d.contact[:d.ncon]} | {int(c.geom1) for c in d.contact[:d.ncon]}
    assert set(slopes.ids.wheel_geoms) <= wheels
    dist = d.contact.dist[:d.ncon]
    assert np.all((dist < 0) & (dist > -2e-3)), dist                 # touching, about 1 mm deep
    R = d.xmat[slopes.ids.chassis_body].reshape(3, 3)
    assert np.arctan2(R[1, 0], R[0, 0]) == pytest.approx(pose[2], abs=1e-5)


def test_each_terrain_has_its_own_image_and_features():
    s = flat_scene(terrain_names=tuple(TERRAINS))
    imgs = [s.images[n] for n in s.terrain_names]
    assert all(im.dtype == np.float32 and im.min() >= 0 and im.max() <= 1 for im in imgs)
    np.testing.assert_array_equal(terrain_image("gravel", 3), terrain_image("gravel", 3))
    f = s.feature_images.reshape(len(imgs), -1, s.feature_images.shape[-1]).mean(1)
    dist = np.linalg.norm(f[:, None] - f[None], axis=-1)
    assert np.all(dist[~np.eye(len(imgs), dtype=bool)] > 1e-2)          # every pair of terrains looks different
    with pytest.raises(ValueError, match="unknown terrain"):
        terrain_image("lava")


def test_images_and_encoder_are_the_shared_ones():
    """One generator (magic_jax.vision.terrain_images) and one default encoder for every world."""
    assert not hasattr(mjx_scenes, "_value_noise") and not hasattr(mjx_scenes, "_own_image")
    assert mjx_scenes.default_encoder is encoders.default_encoder
    s = flat_scene(np.zeros((4, 4), np.int32), terrain_names=tuple(TERRAINS))
    enc = encoders.default_encoder()
    for k, n in enumerate(s.terrain_names):
        assert n in ti.GENERATOR_NAMES
        np.testing.assert_array_equal(s.images[n], ti.terrain_image(n, 0, IMAGE_SHAPE))
        np.testing.assert_array_equal(s.feature_images[k], np.asarray(enc(s.images[n])))


def test_a_terrain_can_show_an_image_file(tmp_path):
    """``images`` replaces a terrain's look by a photo (any size, resized); its physics stays the terrain's."""
    import matplotlib.image

    path = tmp_path / "my_concrete.png"
    matplotlib.image.imsave(path, np.broadcast_to(np.array([90, 90, 200], np.uint8), (50, 70, 3)))
    tm = np.array([[0, 1]], np.int32)
    own = flat_scene(tm, terrain_names=("concrete", "grass"))
    s = flat_scene(tm, terrain_names=("concrete", "grass"), images=(str(path), "grass"))
    assert s.images["concrete"].shape == (*IMAGE_SHAPE, 3)
    np.testing.assert_allclose(s.images["concrete"], np.broadcast_to(np.array([90, 90, 200]) / 255.0,
                                                                     (*IMAGE_SHAPE, 3)), atol=1e-7)
    np.testing.assert_array_equal(s.images["grass"], own.images["grass"])
    assert not np.allclose(s.feature_images[0], own.feature_images[0])
    np.testing.assert_array_equal(s.friction, own.friction)
    with pytest.raises(ValueError, match="one image per terrain"):
        flat_scene(tm, terrain_names=("concrete", "grass"), images=(str(path),))
    with pytest.raises(ValueError, match="not found"):
        slopes_scene(images=(str(tmp_path / "nope.jpg"), "gravel"))


def test_gravel_slope_slips_more_than_flagstone_slope(slopes):
    """MuJoCo C on the slopes scene, straight open-loop drive along +x: on gravel the vehicle loses more
    forward speed to slip and slides faster down the cross-slope than on flagstone."""
    p = slopes.default_params()
    us = np.tile([0.4, 0.0], (600, 1))                       # 30 s from x = -1 m
    poses, vs, _ = native_rollout(slopes, p, us)
    flag = (poses[:, 0] > 1.0) & (poses[:, 0] < 5.0)
    grav = (poses[:, 0] > 8.0) & (poses[:, 0] < 11.0)
    assert flag.sum() > 40 and grav.sum() > 40
    dt = slopes.dt
    vy = np.gradient(poses[:, 1], dt)                       # inertial lateral (downhill is -y) speed
    assert vs[grav, 0].mean() < vs[flag, 0].mean() - 0.005
    assert vy[grav].mean() < vy[flag].mean() - 0.005
    assert vs[flag, 0].mean() > 0.37                          # grippy flagstone: close to the 0.4 m/s command


@jax.jit
def _z_axes(quat):
    return jax.vmap(lambda q: _quat2mat(q)[:, 2])(quat)


def test_the_slope_tilt_turns_the_ground_planes_inside_its_range_and_none_leaves_the_model_as_built(slopes):
    from envs.mjx_randomization import SLOPE, MjxRandomization

    w = slopes
    p = w.default_params()
    qpos = jax.jit(w.initial_qpos)(p.init_pose)
    ground = jax.jit(lambda p: {k: getattr(w.terrain_model(p, qpos), k) for k in ("geom_pos", "geom_quat")})
    built = ground(p)
    for name in ("geom_pos", "geom_quat"):                        # no tilt: the compiled geometry, bit for bit
        np.testing.assert_array_equal(built[name], getattr(w.model, name))
    r, ranges = MjxRandomization.of(**SLOPE)
    keys = jnp.concatenate([jnp.stack([jax.random.key(2), jax.random.key(2), jax.random.key(3)]),
                            jax.random.split(jax.random.key(0), 200)])
    tilts = np.asarray(jax.jit(jax.vmap(lambda k: r(p.replace(randomization=ranges), k).ground_tilt))(keys))
    np.testing.assert_array_equal(tilts[0], tilts[1])             # a pure function of the key
    assert not np.array_equal(tilts[0], tilts[2])
    assert np.all(np.abs(tilts) <= np.asarray(SLOPE["slope_tilt_max"]) + 1e-7)
    assert np.all(np.abs(tilts).max(0) > 0.8 * np.asarray(SLOPE["slope_tilt_max"]))
    assert MjxRandomization()(p, jax.random.key(2)).ground_tilt is None
    # +0.03 rad about x: the flagstone plane (no grade) has a cross-slope of 12 deg + 0.03 rad, in the model's geoms
    # (what MJX collides with) and in the planes reset places the vehicle on; the crease stays at x = 6 m, z = 0
    q = p.replace(ground_tilt=jnp.array([0.03, 0.0]))
    m = ground(q)
    g = w._ground_geoms
    n = np.asarray(_z_axes(m["geom_quat"][g]))
    np.testing.assert_allclose(np.arctan2(-n[0, 1], n[0, 2]), np.radians(12.0) + 0.03, atol=2e-6)
    planes = np.asarray(w.ground_planes(q))
    np.testing.assert_allclose(planes[:, :3], n, atol=2e-6)
    np.testing.assert_allclose(np.einsum("pk,pk->p", planes[:, :3], np.asarray(m["geom_pos"][g])), planes[:, 3],
                               atol=1e-5)
    # +0.02 rad of grade: the gravel plane climbs 5 deg + 0.02 rad along x
    n = np.asarray(_z_axes(ground(p.replace(ground_tilt=jnp.array([0.0, 0.02])))["geom_quat"][g]))
    np.testing.assert_allclose(np.arctan2(-n[1, 0], n[1, 2]), np.radians(5.0) + 0.02, atol=2e-6)
    with pytest.raises(ValueError, match="ground_tilt"):
        w.validate_params(p.replace(ground_tilt=jnp.array([0.5, 0.0])))


@pytest.mark.slow
def test_a_vehicle_resting_on_the_tilted_slope_settles_at_the_new_angle_in_mjx(slopes):
    w = slopes
    base = w.default_params(init_pose=jnp.array([2.0, 0.0, 0.0]))

    @jax.jit
    def settle(tilt):
        p = base.replace(ground_tilt=tilt)
        st = jax.lax.fori_loop(0, 10, lambda i, s: w.step(p, s, jnp.zeros(2)), w.reset(p, jax.random.key(0)))
        z = _quat2mat(st.data.qpos[3:7] / jnp.linalg.norm(st.data.qpos[3:7]))[:, 2]   # chassis up axis
        return jnp.arctan2(-z[1], z[2]), st.data.qpos[2]

    flat, z_flat = settle(jnp.zeros(2))
    tilted, z_tilted = settle(jnp.array([0.035, 0.0]))
    assert float(flat) == pytest.approx(np.radians(12.0), abs=3e-3)       # 0.5 s at rest: on the slope as built
    assert float(tilted) == pytest.approx(np.radians(12.0) + 0.035, abs=3e-3)
    assert float(z_tilted) == pytest.approx(float(z_flat), abs=0.01)       # at x = 2, y = 0 the ground barely moves
