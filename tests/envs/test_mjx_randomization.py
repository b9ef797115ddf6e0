"""Per-seed randomisation of the MJX tracked world (`envs/mjx_randomization.py`): a pure function of the key, inside
its documented ranges, the identity when every range is zero, and each quantity really acting on the world."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mjx_randomization import DEFAULT, FAULT, MjxRandomization, smooth_field
from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld, paper_degradation
from experiments.mjx_common import FrictionJitter


@pytest.fixture(scope="module")
def world():
    return MjxTrackedWorld(flat_scene(terrain_map=np.zeros((40, 40), np.int32), cell_size=0.25))


def _leaves(p):
    return [np.asarray(x) for x in jax.tree.leaves(p)]


def _ranged(p, **kw):
    """(randomiser, params holding its ranges) of MjxRandomization.of(**kw)."""
    r, ranges = MjxRandomization.of(**kw)
    return r, p.replace(randomization=ranges)


def test_the_randomisation_is_a_pure_function_of_the_key(world):
    r, p = _ranged(world.default_params(degradation=paper_degradation()), friction_jitter=(0.1,), **DEFAULT, **FAULT)
    a, b = r(p, jax.random.key(3)), r(p, jax.random.key(3))
    c = r(p, jax.random.key(4))
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.friction_field, c.friction_field)
    assert not np.array_equal(np.asarray(a.degradation.phase), np.asarray(c.degradation.phase))
    batched = jax.vmap(r, in_axes=(None, 0))(p, jax.random.split(jax.random.key(0), 8))   # vmaps with the loop
    assert batched.friction_field.shape == (8, 40, 40)
    world.validate_params(a)


def test_draws_stay_inside_their_documented_ranges(world):
    r, p = _ranged(world.default_params(degradation=paper_degradation()), friction_jitter=(0.1,), **DEFAULT, **FAULT)
    q = jax.vmap(r, in_axes=(None, 0))(p, jax.random.split(jax.random.key(1), 200))
    for name in ("friction_field", "shear_field", "resistance_field"):
        f = np.asarray(getattr(q, name))
        assert f.min() >= 0.5 and f.max() <= 1.5, name
    assert np.asarray(q.shear_field * p.terrain_shear.min()).min() >= 0.010 - 1e-7   # >= 2 physics steps
    assert np.all(np.abs(np.asarray(q.vel_bias)) <= np.asarray(DEFAULT["vel_bias_max"]) + 1e-7)
    assert np.all(np.abs(np.asarray(q.pose_bias)) <= np.asarray(DEFAULT["pose_bias_max"]) + 1e-7)
    assert np.all(np.abs(np.asarray(q.servo_gain) - 1) <= 0.05 + 1e-6)
    assert np.all((np.asarray(q.cmd_delay) >= 0) & (np.asarray(q.cmd_delay) <= 0.02))
    d = q.degradation
    assert np.all(np.abs(np.asarray(d.factor) - 0.7) <= 0.1 + 1e-6)
    assert np.all(np.abs(np.asarray(d.period) - 3.0) <= 0.5 + 1e-6)
    assert np.all((np.asarray(d.phase) >= 0) & (np.asarray(d.phase) < np.asarray(d.period)))
    jit = np.asarray(q.terrain_friction) / np.asarray(p.terrain_friction)
    assert np.all(np.abs(jit - 1) <= 0.1 + 1e-6)
    # the field is smooth: neighbouring cells are far more alike than cells 10 m apart
    f = np.asarray(q.friction_field)
    near = np.abs(np.diff(f, axis=-1)).mean()
    far = np.abs(f[:, :, :1] - f[:, :, -1:]).mean()
    assert near < 0.25 * far


def test_zero_ranges_leave_the_params_unchanged_and_the_jitter_alone_is_the_old_friction_jitter(world):
    p = world.default_params()
    key = jax.random.key(7)
    for q in (p, p.replace(randomization=MjxRandomization.of()[1])):
        same = MjxRandomization()(q, key)           # without ranges, and with every range zero
        assert jax.tree.structure(same) == jax.tree.structure(q)
        for x, y in zip(_leaves(same), _leaves(q)):
            np.testing.assert_array_equal(x, y)
    r, q = _ranged(p, friction_jitter=(0.1, 0.2, 0.3, 0.4))
    np.testing.assert_array_equal(r(q, key).terrain_friction,
                                  FrictionJitter((0.1, 0.2, 0.3, 0.4))(p, key).terrain_friction)


def test_smooth_field_has_unit_variance_at_its_nodes():
    f = jax.vmap(lambda k: smooth_field(k, (64, 64), 8.0))(jax.random.split(jax.random.key(0), 64))
    assert 0.3 < float(jnp.var(f)) < 1.2        # bilinear interpolation between unit-variance nodes


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="must be finite and >= 0"):
        MjxRandomization.of(friction_field_std=-0.1)
    with pytest.raises(ValueError, match="< 1"):
        MjxRandomization.of(servo_gain_range=1.2)


def _variant(base, **kw):
    d = dict(pose_noise_std=jnp.zeros(3), vel_noise_std=jnp.zeros(2), vel_bias=jnp.zeros(2),
             servo_gain=jnp.float32(1.0), cmd_delay=jnp.float32(0.0))
    d.update({k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})
    return base.replace(**d)


def test_noise_gain_and_delay_act_on_the_world():
    """Four worlds through tests/envs/test_mjx_tracked.py's compiled rollout (flat concrete, 0.8 m/s straight, two
    chunks of 20 steps): none; sensor noise and servo gain 1.05; a 20 ms command delay; none again (the batch is 4)."""
    from tests.envs.test_mjx_tracked import B, run, tracked_sim

    sim = tracked_sim()
    base = sim[0].default_params()
    variants = [_variant(base),
                _variant(base, pose_noise_std=[0.01, 0.01, 0.005], vel_noise_std=[0.02, 0.01],
                         servo_gain=1.05),
                _variant(base, cmd_delay=0.02),
                _variant(base)]
    assert len(variants) == B
    _, log = run(sim, variants, np.tile([0.8, 0.0], (B, 1)), seconds=2)
    pose, v, q, wheels = log["pose"], log["v"], log["qpos_xy"], log["wheels"]
    # sensor noise: the measured pose differs from the true one by about its std; without noise it is the truth
    np.testing.assert_array_equal(pose[0, :, :2], q[0])
    assert 0.005 < (pose[1, :, :2] - q[1]).std() < 0.02
    # servo gain 1.05: the wheels turn 5 % faster at steady state
    assert wheels[1, -5:].mean() / wheels[0, -5:].mean() == pytest.approx(1.05, rel=0.01)
    # a 20 ms delay of the new command: the wheels lag in the first step, then the same speed
    assert wheels[2, 0].mean() < 0.8 * wheels[0, 0].mean()
    assert wheels[2, -1].mean() == pytest.approx(wheels[0, -1].mean(), rel=0.01)


def test_experiment_randomisation_config_and_the_paired_bootstrap():
    from experiments import mjx_common

    cfg = mjx_common.RandomizationConfig()
    r, ranges = mjx_common.randomization((0.05, 0.1), cfg)
    assert "friction_field_std" in r.draws and float(ranges.friction_field_std) == np.float32(0.1)
    np.testing.assert_array_equal(ranges.friction_jitter, np.float32([0.05, 0.1]))
    off, off_ranges = mjx_common.randomization((0.05,), cfg.replace(enabled=False))
    assert off == MjxRandomization(field_cells=cfg.field_cells) and off_ranges.nonzero() == ()
    a = np.linspace(1.0, 2.0, 40)
    b = 0.5 * a
    boot = mjx_common.bootstrap_reduction(a, b)
    assert boot["value"] == pytest.approx(50.0) and boot["ci95"] == pytest.approx([50.0, 50.0])
    rng = np.random.default_rng(0)
    noisy = mjx_common.bootstrap_reduction(a, b + 0.2 * rng.standard_normal(40))
    lo, hi = noisy["ci95"]
    assert lo < noisy["value"] < hi and hi - lo > 1.0
    with pytest.raises(ValueError, match="paired"):
        mjx_common.bootstrap_reduction(a, b[:-1])


def test_the_reference_timing_is_pure_in_the_key_inside_its_ranges_and_zero_ranges_keep_the_reference(world):
    from envs.mjx_randomization import REFERENCE
    from experiments import harness
    from magic_jax.reference import PositionGains, PositionReference, line_trajectory

    ref = PositionReference(trajectory=line_trajectory(jnp.zeros(2), 0.0, 0.4), gains=PositionGains())
    r, p = _ranged(world.default_params(), **REFERENCE)
    assert r.retimes_reference
    make = lambda k: r.reference(ref, p, k)  # noqa: E731 - as magic_jax.rollout.seed_world_and_reference calls it
    a, b, c = make(jax.random.key(5)), make(jax.random.key(5)), make(jax.random.key(6))
    assert float(a.delay) == float(b.delay) and float(a.time_scale) == float(b.time_scale)
    assert float(a.delay) != float(c.delay) and float(a.time_scale) != float(c.time_scale)
    q = jax.vmap(make)(jax.random.split(jax.random.key(0), 200))          # vmaps with the closed loop
    d, s = np.asarray(q.delay), np.asarray(q.time_scale)
    assert d.min() >= 0 and d.max() <= REFERENCE["ref_delay_max"] and d.max() > 0.8 * REFERENCE["ref_delay_max"]
    assert np.abs(s - 1).max() <= REFERENCE["ref_time_scale_range"] + 1e-6
    # zero ranges: the one reference of every seed, exactly the earlier runs' make_reference
    same, q = _ranged(world.default_params(), **DEFAULT)
    assert same.reference(ref, q, jax.random.key(1)) is ref
    assert MjxRandomization().reference(ref, p, jax.random.key(1)) is ref
    assert harness.fixed_reference(ref)(jax.random.key(1)) is ref   # the randomiser retimes, not make_reference



def test_the_camera_draws_are_pure_in_the_key_inside_their_ranges_and_zero_ranges_keep_the_features(world):
    from envs.mjx_randomization import CAMERA, TerrainCamera, gaussian_blur

    p = world.default_params()
    cam = TerrainCamera.of_scene(world.scene)
    assert cam == TerrainCamera.of_scene(world.scene) and hash(cam) == hash(TerrainCamera.of_scene(world.scene))
    r, ranges = MjxRandomization.of(**CAMERA, camera=cam)
    keys = jnp.concatenate([jnp.stack([jax.random.key(5), jax.random.key(5), jax.random.key(6)]),
                            jax.random.split(jax.random.key(0), 400)])
    gain, offset, sigma = (np.asarray(x) for x in jax.jit(jax.vmap(r.camera_draw, in_axes=(None, 0)))(ranges, keys))
    assert gain[0] == gain[1] and offset[0] == offset[1] and sigma[0] == sigma[1]
    assert gain[0] != gain[2] and offset[0] != offset[2] and sigma[0] != sigma[2]
    assert np.abs(gain - 1).max() <= CAMERA["exposure_gain_range"] + 1e-6 and np.abs(gain - 1).max() > 0.15
    assert np.abs(offset).max() <= CAMERA["exposure_offset_max"] + 1e-7
    assert sigma.min() >= 0 and sigma.max() <= CAMERA["blur_sigma_max"] and sigma.max() > 0.8
    img = jnp.asarray(world.scene.images["grass"])
    blur = jax.jit(gaussian_blur, static_argnums=2)
    np.testing.assert_array_equal(blur(img, 0.0, 3), img)                    # sigma 0: the image, exactly
    assert float(jnp.abs(blur(img, 1.0, 3).mean() - img.mean())) < 2e-3      # blur keeps the mean
    # zero camera ranges (the camera given or not): the params unchanged; ranges without a camera are refused
    r0, zero = MjxRandomization.of(camera=cam)
    same = r0(p.replace(randomization=zero), jax.random.key(5))
    np.testing.assert_array_equal(same.feature_map, p.feature_map)
    with pytest.raises(ValueError, match="camera"):
        MjxRandomization.of(**CAMERA)


@pytest.mark.slow
def test_the_camera_randomisation_reencodes_blurred_exposed_images_into_the_seed_feature_map(world):
    from envs.mjx_randomization import CAMERA, TerrainCamera

    cam = TerrainCamera.of_scene(world.scene)
    r, p = _ranged(world.default_params(), **CAMERA, camera=cam)
    feats = jax.jit(cam.feature_images, static_argnums=3)
    # the identity camera gives back the scene's features; the offset and the blur each move them
    ident = np.asarray(feats(1.0, 0.0, 0.0, 3))
    np.testing.assert_allclose(ident, world.scene.feature_images, atol=1e-5)
    assert np.abs(np.asarray(feats(1.0, 0.02, 0.0, 3)) - ident).max() > 0.05
    assert np.abs(np.asarray(feats(1.0, 0.0, 1.0, 3)) - ident).max() > 0.05
    # the seed's feature map: its draw's images through the encoder, tiled over the map; pure in the key
    keys = jnp.stack([jax.random.key(5), jax.random.key(5), jax.random.key(6)])
    fm = np.asarray(jax.jit(jax.vmap(lambda k: r(p, k).feature_map))(keys))     # vmaps with the closed loop
    np.testing.assert_array_equal(fm[0], fm[1])
    assert not np.array_equal(fm[0], fm[2])
    g, o, sg = r.camera_draw(p.randomization, keys[0])
    tm, rc = np.asarray(p.terrain_map), np.arange(40) % 8                     # 128-px images, 16-px patches
    want = np.asarray(feats(g, o, sg, 3))[tm, rc[:, None], rc[None, :]]
    np.testing.assert_allclose(fm[0], want, atol=1e-5)


def test_the_eval_configs_turn_the_new_ranges_on_and_the_training_drives_share_the_camera_and_slope_ranges(world):
    from envs import mjx_randomization as R
    from experiments import mjx_common, mjx_degradation, mjx_slopes

    slopes, degr = mjx_slopes.default_config(), mjx_degradation.default_config()
    e, er = mjx_common.randomization(slopes.eval.friction_jitter, slopes.eval.randomization, world)
    assert float(er.ref_delay_max) == R.REFERENCE["ref_delay_max"] and e.camera == R.TerrainCamera.of_scene(world.scene)
    np.testing.assert_array_equal(er.slope_tilt_max, np.float32(R.SLOPE["slope_tilt_max"]))
    assert float(er.blur_sigma_max) == R.CAMERA["blur_sigma_max"] and e.blur_radius == 3
    assert {"ref_delay_max", "slope_tilt_max", "blur_sigma_max"} <= set(e.draws)
    with pytest.raises(ValueError, match="camera"):                # camera ranges without the scene's images
        mjx_common.randomization(slopes.eval.friction_jitter, slopes.eval.randomization)
    d = degr.eval.randomization
    assert d.slope_tilt_max == (0.0, 0.0) and d.fault_phase and d.exposure_gain_range == R.CAMERA["exposure_gain_range"]
    # enabled=false: every range zero, so the world, the features and the reference are the earlier runs'
    off, _ = mjx_common.randomization((0.05,), slopes.eval.randomization.replace(enabled=False))
    assert off == MjxRandomization(field_cells=off.field_cells) and not off.retimes_reference
    # the training drives: the evaluation's camera and slope ranges (no reference timing: a driver has none), so a
    # log made before those ranges existed is not this config's, and one made under it is
    data = slopes.data.to_dict()
    t = slopes.data.randomization
    assert t.slope_tilt_max == R.SLOPE["slope_tilt_max"] and t.blur_sigma_max == R.CAMERA["blur_sigma_max"]
    assert t.ref_delay_max == 0.0 and t.ref_time_scale_range == 0.0
    assert mjx_common.randomization((0.05,), t, world)[0].randomizes_camera
    new = ("ref_delay_max", "ref_time_scale_range", "slope_tilt_max", "exposure_gain_range", "exposure_offset_max",
           "blur_sigma_max")
    old_log = dict(data, randomization={k: v for k, v in data["randomization"].items() if k not in new})
    assert not mjx_common.same_data_config(old_log, data)         # a log without camera blur: not this config's
    assert mjx_common.same_data_config(data, data)
    assert not mjx_common.same_data_config(dict(old_log, num_drives=5), data)
