"""The randomisation's ranges are leaves of the MJX world's params (issue 17): params that differ only in a range
share one compiled randomiser, the draws scale with the range (zero: the unrandomised value), the reference's timing
is drawn from the params' ranges in `magic_jax.rollout.seed_world_and_reference`, and `make sweep` builds range axes
of mjx_slopes as per-point params of one world and one randomiser. No closed loop is compiled here."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mjx_randomization import (DEFAULT, FAULT, RANGE_SHAPES, REFERENCE, SLOPE, MjxRandomization,
                                    RandomizationRanges)
from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld, paper_degradation
from magic_jax.reference import PositionGains, PositionReference, line_trajectory
from magic_jax.rollout import seed_world_and_reference

RANGES = dict(friction_jitter=(0.1,), **DEFAULT, **FAULT, **REFERENCE, **SLOPE)
REF = PositionReference(trajectory=line_trajectory(jnp.zeros(2), 0.0, 0.4), gains=PositionGains())


@pytest.fixture(scope="module")
def world():
    return MjxTrackedWorld(flat_scene(terrain_map=np.zeros((16, 16), np.int32), cell_size=0.25))


@pytest.fixture(scope="module")
def setup(world):
    r, ranges = MjxRandomization.of(**RANGES)
    return r, ranges, world.default_params(degradation=paper_degradation()).replace(randomization=ranges)


def _scaled(ranges, s):
    return jax.tree.map(lambda x: s * x, ranges)


def test_one_compiled_randomiser_for_any_range_values_and_the_draws_scale_with_the_range(setup):
    r, ranges, p = setup
    traces = []

    def draw(params, keys):
        traces.append(1)
        return jax.vmap(lambda k: seed_world_and_reference(params, lambda kr: REF, k, r))(keys)

    f = jax.jit(draw)
    keys = jax.random.split(jax.random.key(0), 6)
    (w1, r1), (w2, r2), (w0, r0) = (f(p.replace(randomization=_scaled(ranges, s)), keys) for s in (1.0, 2.0, 0.0))
    assert len(traces) == 1 and f._cache_size() == 1               # three range values, one trace, one compile
    # the same uniforms times twice the range: exactly twice the offsets
    for name in ("pose_bias", "vel_bias", "cmd_delay", "ground_tilt"):
        np.testing.assert_array_equal(np.asarray(getattr(w2, name)), 2 * np.asarray(getattr(w1, name)), err_msg=name)
        assert np.abs(np.asarray(getattr(w1, name))).max() > 0, name
    np.testing.assert_array_equal(np.asarray(r2.delay), 2 * np.asarray(r1.delay))
    # factors 1 + r u: twice the deviation, to the rounding of the sum
    np.testing.assert_allclose(np.asarray(w2.servo_gain) - 1, 2 * (np.asarray(w1.servo_gain) - 1), rtol=0, atol=3e-7)
    np.testing.assert_allclose(np.asarray(r2.time_scale) - 1, 2 * (np.asarray(r1.time_scale) - 1), rtol=0, atol=3e-7)
    # zero ranges: every drawn quantity at its unrandomised value
    for name in ("pose_bias", "vel_bias", "cmd_delay", "ground_tilt", "pose_noise_std", "vel_noise_std",
                 "cmd_noise_std"):
        assert not np.asarray(getattr(w0, name)).any(), name
    for name in ("servo_gain", "friction_field", "shear_field", "resistance_field"):
        np.testing.assert_array_equal(np.asarray(getattr(w0, name)), 1.0, err_msg=name)
    np.testing.assert_array_equal(np.asarray(w0.terrain_friction),
                                  np.broadcast_to(p.terrain_friction, w0.terrain_friction.shape))
    np.testing.assert_array_equal(np.asarray(w0.degradation.factor), np.float32(0.7))
    np.testing.assert_array_equal(np.asarray(w0.degradation.period), 3.0)
    assert not np.asarray(r0.delay).any() and (np.asarray(r0.time_scale) == 1).all()


def test_the_draws_are_pure_in_the_key_and_stay_inside_the_params_ranges(setup):
    r, ranges, p = setup
    half = p.replace(randomization=_scaled(ranges, 0.5))
    keys = jnp.concatenate([jnp.stack([jax.random.key(3), jax.random.key(3), jax.random.key(4)]),
                            jax.random.split(jax.random.key(1), 100)])
    w, ref = jax.jit(jax.vmap(lambda k: seed_world_and_reference(half, lambda kr: REF, k, r)))(keys)
    leaves = [np.asarray(x) for x in jax.tree.leaves((w, ref))]
    for x in leaves:
        if x.ndim and x.shape[0] == keys.shape[0]:
            np.testing.assert_array_equal(x[0], x[1])                   # same key, same draws
    assert not np.array_equal(np.asarray(w.pose_bias[0]), np.asarray(w.pose_bias[2]))
    assert float(ref.delay[0]) != float(ref.delay[2])
    h = {k: np.asarray(getattr(half.randomization, k)) for k in RANGE_SHAPES}
    tol = 1e-6
    assert np.all(np.abs(np.asarray(w.pose_bias)) <= h["pose_bias_max"] + tol)
    assert np.all(np.abs(np.asarray(w.vel_bias)) <= h["vel_bias_max"] + tol)
    assert np.all(np.abs(np.asarray(w.ground_tilt)) <= h["slope_tilt_max"] + tol)
    assert np.all(np.abs(np.asarray(w.servo_gain) - 1) <= h["servo_gain_range"] + tol)
    assert np.all((np.asarray(w.cmd_delay) >= 0) & (np.asarray(w.cmd_delay) <= h["cmd_delay_max"] + tol))
    assert np.all(np.abs(np.asarray(w.degradation.factor) - 0.7) <= h["fault_factor_range"] + tol)
    assert np.all((np.asarray(ref.delay) >= 0) & (np.asarray(ref.delay) <= h["ref_delay_max"] + tol))
    assert np.all(np.abs(np.asarray(ref.time_scale) - 1) <= h["ref_time_scale_range"] + tol)
    np.testing.assert_array_equal(np.asarray(w.pose_noise_std[0]), h["pose_noise_std"])
    # the largest draws reach most of the (halved) range: the range, not the randomiser's build, sets them
    assert np.abs(np.asarray(w.pose_bias)).max(0)[0] > 0.8 * h["pose_bias_max"][0]


def test_bad_ranges_and_params_without_ranges_are_refused(setup, world):
    r, ranges, p = setup
    with pytest.raises(ValueError, match="pose_bias_max must be a list of 3 numbers"):
        RandomizationRanges.of(pose_bias_max=(0.01, 0.01))
    with pytest.raises(ValueError, match="unknown randomisation range"):
        RandomizationRanges.of(pose_bias=(0.01, 0.01, 0.0))
    with pytest.raises(ValueError, match="cmd_delay_max must be finite and >= 0"):
        world.validate_params(p.replace(randomization=ranges.replace(cmd_delay_max=jnp.float32(-0.01))))
    with pytest.raises(ValueError, match="params hold no ranges"):
        r(p.replace(randomization=None), jax.random.key(0))
    # which ranges are drawn is static: nonzero ranges the randomiser does not draw are named
    r_off, _ = MjxRandomization.of(**DEFAULT)
    assert r_off.not_drawn(ranges) == ("fault_factor_range", "fault_period_range", "slope_tilt_max",
                                       "ref_delay_max", "ref_time_scale_range")
    assert hash(r) == hash(MjxRandomization.of(**RANGES)[0]) and r == MjxRandomization.of(**RANGES)[0]


@pytest.fixture(scope="module")
def slopes_world():
    from experiments import mjx_common, mjx_slopes

    return mjx_common.slopes_world(mjx_slopes.default_config()["scene"])


@pytest.fixture
def stubbed(monkeypatch, slopes_world):
    """mjx_slopes without the system identification and the trained basis (the PD and constant-Phi rows need
    neither), on one slopes world built once."""
    from experiments import mjx_common

    A, B = -2.0 * jnp.eye(2), 2.0 * jnp.eye(2)
    monkeypatch.setattr(mjx_common, "nominal_model", lambda d: (A, B, None))
    monkeypatch.setattr(mjx_common, "slopes_basis", lambda c, print_fn=print: (None, {"theta_converged": [0.0]}))
    monkeypatch.setattr(mjx_common, "slopes_world", lambda scene, dt=mjx_common.TRAIN_DT: slopes_world)


def _build(axes, fixed=None):
    from experiments import sweep

    cfg = sweep.SweepConfig(target="mjx_slopes", axes=axes, controllers=("constant_phi", "pd"), fixed=fixed or {})
    sweep.validate_config(cfg)
    return sweep.build_points(cfg, "slopes", sweep.points(cfg))


def test_a_sweep_of_mjx_slopes_over_ranges_builds_one_world_and_randomiser_with_per_point_range_leaves(stubbed):
    from magic_jax.sweep import stack_points

    axes = {"eval.randomization.pose_bias_max": [[0, 0, 0], [0.01, 0.01, 0.005]],
            "eval.randomization.ref_delay_max": [0.0, 0.25]}
    world, wps, cps, make_ref, n_steps, metric_fn, randomize, base = _build(axes)
    assert len(wps) == 4 and {"pose_bias_max", "ref_delay_max"} <= set(randomize.draws)
    assert randomize.retimes_reference and randomize.camera is not None
    _, batched = stack_points(wps, "world params")
    flat = jax.tree_util.tree_flatten_with_path(batched)[0]
    assert sorted(jax.tree_util.keystr(k) for k, b in flat if b) == [".randomization.pose_bias_max",
                                                                       ".randomization.ref_delay_max"]
    np.testing.assert_array_equal(np.asarray(wps[1].randomization.pose_bias_max), 0.0)
    np.testing.assert_array_equal(np.asarray(wps[3].randomization.pose_bias_max), np.float32([0.01, 0.01, 0.005]))
    assert [float(w.randomization.ref_delay_max) for w in wps] == [0.0, 0.25, 0.0, 0.25]
    # the reference is the same for every point; each seed's timing is drawn from its point's params
    assert make_ref(jax.random.key(0)).delay is None
    _, ref = seed_world_and_reference(wps[1], make_ref, jax.random.key(0), randomize)
    _, ref0 = seed_world_and_reference(wps[0], make_ref, jax.random.key(0), randomize)
    assert float(ref0.delay) == 0.0 < float(ref.delay) <= 0.25


def test_a_sweep_point_that_needs_another_compiled_randomiser_fails_with_one_clear_error(stubbed):
    from experiments import sweep

    with pytest.raises(ValueError, match=r"fault_factor_range is nonzero at this point but zero in the sweep's base "
                                         r"config.*set it nonzero in `fixed`"):
        _build({"eval.randomization.fault_factor_range": [0.0, 0.1]})
    with pytest.raises(ValueError, match="blur_sigma_max exceeds the base config's"):
        _build({"eval.randomization.blur_sigma_max": [0.5, 2.0]})
    with pytest.raises(ValueError, match="pose_bias_max must be a list of 3 numbers"):
        _build({"eval.randomization.pose_bias_max": [[0.01, 0.01]]})
    with pytest.raises(ValueError, match="randomisation ranges must be >= 0"):
        sweep.validate_config(sweep.SweepConfig(target="mjx_slopes", axes={"eval.randomization.ref_delay_max": [-1]}))
    # on in the base config (``fixed``), its values, zero included, are one compiled loop
    *_, randomize, _ = _build({"eval.randomization.fault_factor_range": [0.0, 0.1]},
                              fixed={"eval.randomization.fault_factor_range": 0.05})
    assert "fault_factor_range" in randomize.draws
