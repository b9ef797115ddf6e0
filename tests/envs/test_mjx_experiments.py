"""The MJX experiments' entry points: inputs are validated before tracing, and the diagnostics they report.

No MJX step is compiled here: `run_monte_carlo` validates before it jits, and the statistics are checked on
hand-made trajectories whose answers are known.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld, paper_degradation
from experiments import harness, mjx_common, mjx_degradation, mjx_slopes
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.reference import PositionGains, PositionReference, figure8_trajectory
from magic_jax.rollout import Trajectory, run_monte_carlo

A = jnp.diag(jnp.array([-4.0, -3.8]))
B = jnp.diag(jnp.array([3.8, 2.1]))


@pytest.fixture(scope="module")
def world():
    return MjxTrackedWorld(flat_scene(terrain_names=("concrete",)))


def controller(dt, **kw):
    args = dict(A=A, B=B, dt=dt, basis=constant_phi(), k_d=[0.5, 1.6], gamma0=0.2, Q=0.1, R=5.0, lam=0.01,
                law="diagonal")
    args.update(kw)
    return make_controller(**args)


def reference(k_p=0.8):
    traj = figure8_trajectory(jnp.zeros(2), 2.0, 30.0)
    return PositionReference(trajectory=traj, gains=PositionGains(k_p=jnp.full(2, k_p), k_psi=jnp.float32(2.3)))


def inputs(world, n=2, **deg):
    base = world.default_params()
    if deg:
        base = base.replace(degradation=paper_degradation().replace(**{k: jnp.float32(v) for k, v in deg.items()}))
    params = mjx_common.seed_params(base, [0.0, 0.0, 0.0], [0.05, 0.05, 0.03])
    keys = jnp.stack([jax.random.key(i) for i in range(n)])
    return params, keys


@pytest.mark.parametrize("case, match", [
    ("dt", "controller dt"),
    ("k_d", "law.k_d"),
    ("R", "adaptation.R"),
    ("single_key", "batch of PRNG keys"),
    ("float_keys", "batch of PRNG keys"),
    ("factor", "degradation factor"),
    ("k_p", "reference.gains.k_p"),
    ("n_steps", "n_steps"),
])
def test_closed_loop_rejects_bad_inputs_before_tracing(world, case, match):
    params, keys = inputs(world, factor=1.5 if case == "factor" else 0.7)
    cp = controller(world.dt)
    ref, n_steps = reference(), 10
    if case == "dt":
        cp = controller(2 * world.dt)
    elif case == "k_d":
        cp = controller(world.dt, k_d=[0.5, -1.0])
    elif case == "R":
        cp = controller(world.dt, R=-5.0)
    elif case == "single_key":
        keys = jax.random.key(0)
    elif case == "float_keys":
        keys = jnp.zeros((2, 2), jnp.float32)
    elif case == "k_p":
        ref = reference(k_p=-0.8)
    elif case == "n_steps":
        n_steps = 0
    with pytest.raises(ValueError, match=match):
        run_monte_carlo(world, params, cp, harness.fixed_reference(ref), keys, n_steps,
                        randomize=mjx_common.FrictionJitter((0.05,)))


def test_no_seeds_is_a_value_error():
    with pytest.raises(ValueError, match="at least one seed"):
        harness.seed_keys([])


def test_friction_jitter_is_a_pure_function_of_the_key(world):
    base = world.default_params()
    jitter = mjx_common.FrictionJitter((0.05,))
    a, b = (jitter(base, jax.random.key(k)).terrain_friction for k in (3, 3))
    np.testing.assert_array_equal(a, b)
    c = jitter(base, jax.random.key(4)).terrain_friction
    assert not np.allclose(a, c)
    ratio = np.asarray(c) / np.asarray(base.terrain_friction)
    assert ((ratio >= 0.95) & (ratio <= 1.05)).all()
    assert hash(jitter) == hash(mjx_common.FrictionJitter((0.05,)))   # one compiled loop per jitter value


def test_input_limits():
    lo, hi = mjx_common.input_limits(None)
    assert np.all(np.isneginf(lo)) and np.all(np.isposinf(hi))
    lo, hi = mjx_common.input_limits([[-1, -3], [1, 3]])
    np.testing.assert_array_equal(hi, [1.0, 3.0])
    lo, hi = mjx_common.input_limits([-2, 2])                  # one number for both inputs
    np.testing.assert_array_equal(lo, [-2.0, -2.0])
    for bad in ([[1, -3], [-1, 3]], [[-1, -3, 0], [1, 3, 0]], [[np.nan, -3], [1, 3]], [1, 2, 3], "box", [[-1, -3]]):
        with pytest.raises(ValueError, match="u_limits"):
            mjx_common.input_limits(bad)


def test_default_configs_have_no_controller_side_clip_but_report_the_box():
    cfg = mjx_degradation.default_config()
    assert cfg["u_limits"] is None and mjx_slopes.default_config()["u_limits"] is None
    lo, hi = mjx_common.input_limits(cfg["box_u_limits"])
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    cps = mjx_common.controllers(cfg, A, B, 0.05, ("pd", "constant_phi"), u_limits=cfg["box_u_limits"])
    np.testing.assert_array_equal(cps["constant_phi"].u_max, hi)


def fake_trajectory(u, phi, phi_theta, S=3, T=5):
    z = np.zeros
    return Trajectory(pose=z((S, T, 3)), v=z((S, T, 2)), v_ref=z((S, T, 2)), p_d=z((S, T, 2)),
                      u=np.broadcast_to(u, (S, T, 2)), s=z((S, T, 2)), y=z((S, T, 2)), theta=z((S, T, 4)),
                      Gamma=z((S, T, 4, 4)), phi=np.broadcast_to(phi, (S, T, 2, 2, 4)),
                      phi_theta=np.broadcast_to(phi_theta, (S, T, 2, 2)), terrain=z((S, T)),
                      singular=z((S, T), bool), saturated=z((S, T), bool), gamma_bounded=z((S, T), bool))


def test_stats_diagnostics(world):
    limit = float(np.abs(world.mj_model.actuator_ctrlrange).min())
    hw = world.ids.half_track_width
    # u_omega such that the right track asks for 0.1 m/s more than the actuators allow; the left stays inside
    u = np.array([limit / 2, (limit / 2 + 0.1) / hw])
    phi = np.asarray(constant_phi().matrices)
    phi_theta = np.array([[0.0, 0.0], [0.0, -2.0]])           # B_hat = diag(3.8, 0.1)
    st = mjx_common.mjx_statistics(fake_trajectory(u, phi, phi_theta), 0.05, B=B, world=world, box=[[-1, -3], [1, 3]])
    np.testing.assert_allclose(st["phi_singular_values_median"], np.ones(4), rtol=1e-6)   # eq:constant_phi
    np.testing.assert_allclose(st["min_sigma_B_hat"]["median"], 0.1, rtol=1e-5)
    assert limit == 2.0                                # assets/gvrbot.xml: ctrlrange="-2 2" (track speed, m/s)
    assert st["track_limit_steps"] == 3 * 5
    assert u[1] > 3 and st["steps_outside_box"] == 3 * 5      # u_omega = 5.5 rad/s is outside the box
    np.testing.assert_allclose(st["max_abs_u"], np.abs(u), rtol=1e-6)
    # The fault scales the right track by 0.3 while on (the first 1.5 s of every 3 s), so only the fault-off
    # steps send the right track beyond the limit; the left never exceeds it. The count follows the world's own
    # float32 clock: its t at step 30 is 1.4999996 s, so there the fault is still on (31 on, 29 off steps).
    deg = paper_degradation()
    st = mjx_common.mjx_statistics(fake_trajectory(u, phi, phi_theta, T=60), world.dt, world=world, degradation=deg)
    on = np.asarray(world.degradation_active(deg, world.control_times(60)))
    np.testing.assert_array_equal(on, np.repeat([1.0, 0.0], [31, 29]))
    assert st["track_limit_steps"] == 3 * 29
    # a basis scaled by 0.01 moves B_hat 100 times less per unit of theta
    st = mjx_common.mjx_statistics(fake_trajectory(np.zeros(2), 0.01 * phi, np.zeros((2, 2))), 0.05, B=B, world=world)
    np.testing.assert_allclose(st["phi_singular_values_median"], 0.01 * np.ones(4), rtol=1e-5)
    np.testing.assert_allclose(st["min_sigma_B_hat"]["median"], 2.1, rtol=1e-6)
    assert st["track_limit_steps"] == 0


def test_experiments_reject_bad_seeds_and_limits_before_any_work(tmp_path):
    for run in (mjx_slopes.run, mjx_degradation.run):
        with pytest.raises(ValueError, match="at least one seed"):
            run([], out_dir=str(tmp_path))
    bad = mjx_degradation.default_config().replace(box_u_limits=((1.0, 3.0), (-1.0, -3.0)))
    with pytest.raises(ValueError, match="u_limits"):
        mjx_degradation.run([0], bad, out_dir=str(tmp_path))
    bad = mjx_slopes.default_config().replace(u_limits=((-1.0, -3.0),))
    with pytest.raises(ValueError, match="u_limits"):
        mjx_slopes.run([0], bad, out_dir=str(tmp_path))
    assert not any(tmp_path.iterdir())          # nothing was written
