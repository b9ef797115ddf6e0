"""References (eq:v_I_error, eq:kinematic_angle, eq:psi_ref), the analytic world's integrators and the metrics."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.terrain import uniform_terrain
from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.metrics import cumulative_error, position_rmse, seed_statistics
from magic_jax.reference import (PositionGains, PositionReference, circle_trajectory, figure8_trajectory,
                                 line_trajectory, random_smooth_trajectory, random_velocity_reference,
                                 reference_heading, reference_yaw_rate)
from magic_jax.rollout import rollout
from magic_jax.vehicle import nominal_matrices


def test_yaw_rate_wraps_the_heading_error():
    # psi just below +pi, psi_ref just above -pi: the error is 0.02 rad, not 2 pi - 0.02.
    w = reference_yaw_rate(jnp.pi - 0.01, -jnp.pi + 0.01, 0.0, 2.0)
    np.testing.assert_allclose(float(w), 2.0 * 0.02, rtol=1e-4)


def test_psi_ref_switches_to_psi_d_below_v_eps():
    assert float(reference_heading(jnp.array([0.0, 1.0]), 0.3, 1e-2)) == pytest.approx(np.pi / 2)
    assert float(reference_heading(jnp.array([0.01, 0.0]), 0.3, 1e-2)) == pytest.approx(0.3)


def test_trajectory_derivatives_are_consistent():
    for traj in (line_trajectory([1.0, 2.0], 0.4, 0.7), circle_trajectory([0.0, 0.0], 3.0, 0.5),
                 figure8_trajectory([0.0, 0.0], 4.0, 30.0), random_smooth_trajectory(jax.random.key(0), [0.0, 0.0])):
        t, h = 3.7, 1e-3
        p1, v, a = traj.desired(t)
        p2, v2, _ = traj.desired(t + h)
        p0, v0, _ = traj.desired(t - h)
        np.testing.assert_allclose((p2 - p0) / (2 * h), v, atol=2e-3)
        np.testing.assert_allclose((v2 - v0) / (2 * h), a, atol=2e-3)
    p, v, _ = circle_trajectory([1.0, -1.0], 3.0, 0.5).desired(0.0)
    np.testing.assert_allclose(p, [4.0, -1.0], atol=1e-6)
    assert np.linalg.norm(v) == pytest.approx(0.5, rel=1e-5)


@pytest.mark.parametrize("name", ["line", "circle", "figure8"])
def test_position_references_are_tracked_on_the_exact_model(name):
    dt, T = 0.05, 1200
    world = TrackedAnalyticWorld(dt=dt)
    wp = world.default_params(terrain=uniform_terrain(1.0)).replace(start_box=jnp.array([-0.3, 0.3, -0.3, 0.3]))
    A, B = nominal_matrices(wp.vehicle)
    # tab:control_coeffs_slopes
    cp = make_controller(A, B, dt, constant_phi(), k_d=[0.5, 1.6], gamma0=0.2, Q=0.1, R=5.0, lam=0.01, adapt=False)
    traj = {"line": line_trajectory([0.0, 0.0], 0.0, 0.5), "circle": circle_trajectory([-3.0, 0.0], 3.0, 0.5),
            "figure8": figure8_trajectory([0.0, 0.0], 4.0, 40.0)}[name]
    ref = PositionReference(trajectory=traj, gains=PositionGains())
    out = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(0), T))()
    err = np.linalg.norm(np.asarray(out.pose[:, :2] - out.p_d), axis=-1)
    assert np.isfinite(err).all()
    assert err[-400:].max() < 0.15, err[-400:].max()


def test_rk4_matches_the_exact_solution_and_euler_is_worse():
    """v_dot = A v + B u with u held: v(dt) = e^{A dt} v0 + A^-1 (e^{A dt} - I) B u (A diagonal)."""
    dt = 0.05
    u = jnp.array([0.8, -0.4])
    errs = {}
    for integrator in ("rk4", "euler"):
        world = TrackedAnalyticWorld(dt=dt, integrator=integrator, substeps=2)
        wp = world.default_params(terrain=uniform_terrain(0.7))
        st = world.reset(wp, jax.random.key(0))
        st = st.replace(v=jnp.array([0.3, 0.2]))
        A, B = nominal_matrices(wp.vehicle)
        a = np.diag(np.asarray(A))
        e = np.exp(a * dt)
        exact = e * np.asarray(st.v) + (e - 1) / a * (0.7 * np.asarray(B) @ np.asarray(u))
        errs[integrator] = np.abs(np.asarray(world.step(wp, st, u).v) - exact).max()
    assert errs["rk4"] < 1e-5
    assert errs["euler"] > 100 * errs["rk4"]


def test_velocity_reference_derivative_is_exact():
    dt, T = 0.01, 3000
    ref = random_velocity_reference(jax.random.key(4), T, dt)
    v, v_dot = np.asarray(ref.v), np.asarray(ref.v_dot)
    fd = (v[2:] - v[:-2]) / (2 * dt)
    np.testing.assert_allclose(fd, v_dot[1:-1], atol=0.02 * np.abs(v_dot).max() + 1e-3)


def test_metrics_match_their_formulas():
    rng = np.random.default_rng(0)
    p, p_d = rng.normal(size=(5, 50, 2)), rng.normal(size=(5, 50, 2))
    np.testing.assert_allclose(np.asarray(position_rmse(p, p_d)),
                               np.sqrt(((p - p_d) ** 2).sum(-1).mean(-1)), rtol=1e-5)
    v = np.zeros((3, 100, 2))
    v_ref = np.tile([0.3, 0.4], (3, 100, 1))
    np.testing.assert_allclose(np.asarray(cumulative_error(v, v_ref, 0.05)), 0.5 * 100 * 0.05, rtol=1e-5)
    st = seed_statistics(np.arange(41.0))
    assert st["median"] == 20 and st["p25"] == 10 and st["p75"] == 30 and st["mean"] == 20


def test_psi_ref_branch_switch_does_not_spike_omega_ref():
    """A target that stops (speed 0): ||v_ref^I||^2 falls below v_eps and psi_ref switches to psi_d."""
    dt, T = 0.05, 400
    world = TrackedAnalyticWorld(dt=dt)
    wp = world.default_params(terrain=uniform_terrain(1.0)).replace(start_box=jnp.array([-1.0, 1.0, -1.0, 1.0]))
    A, B = nominal_matrices(wp.vehicle)
    cp = make_controller(A, B, dt, constant_phi(), k_d=[0.5, 1.6], gamma0=0.2, Q=0.1, R=5.0, lam=0.01, adapt=False)
    ref = PositionReference(trajectory=line_trajectory([0.0, 0.0], 0.0, 0.0), gains=PositionGains())
    out = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(0), T))()
    assert np.abs(np.asarray(out.v_ref[:, 1])).max() < 10.0
    assert np.linalg.norm(np.asarray(out.pose[-1, :2])) < 0.2


def test_a_delayed_time_scaled_reference_holds_at_rest_then_runs_the_trajectory_late_and_faster():
    traj = figure8_trajectory(jnp.zeros(2), 2.0, 30.0)
    plain = PositionReference(trajectory=traj, gains=PositionGains())
    timed = plain.replace(delay=jnp.float32(0.3), time_scale=jnp.float32(1.1))
    p0, v0, _ = traj.desired(0.0)
    t = jnp.array([0.0, 0.1, 0.25, 0.3, 1.0, 7.7], jnp.float32)
    p, v, a, psi = jax.jit(jax.vmap(timed.desired))(t)
    pe, ve, ae = jax.vmap(traj.desired)(1.1 * jnp.maximum(t - 0.3, 0.0))
    hold = np.asarray(t) < 0.3                        # before the delay: p_d(0), at rest, heading of the start
    np.testing.assert_allclose(p[hold], np.broadcast_to(p0, (3, 2)), atol=1e-7)
    np.testing.assert_array_equal(v[hold], 0.0)
    np.testing.assert_array_equal(a[hold], 0.0)
    np.testing.assert_allclose(psi[hold], np.arctan2(v0[1], v0[0]), atol=1e-6)
    np.testing.assert_allclose(p[~hold], pe[~hold], atol=2e-6)   # after: p(s (t - delay)), v x s, a x s^2
    np.testing.assert_allclose(v[~hold], 1.1 * np.asarray(ve)[~hold], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a[~hold], 1.21 * np.asarray(ae)[~hold], rtol=1e-5, atol=1e-6)
    # a delay of 0 and a scale of 1 is the plain reference, step for step, and None is the plain code path
    unit = plain.replace(delay=jnp.float32(0.0), time_scale=jnp.float32(1.0))
    pose = jnp.array([0.1, -0.05, 0.7])

    def run(ref):
        return jax.lax.scan(lambda st, k: ref.step(st, k, pose, 0.05)[::-1], ref.init(pose), jnp.arange(5))[1]

    for x, y in zip(jax.tree.leaves(jax.jit(run)(plain)), jax.tree.leaves(jax.jit(run)(unit))):
        np.testing.assert_array_equal(x, y)
    from magic_jax.validation import validate_reference
    with pytest.raises(ValueError, match="reference.delay"):
        validate_reference(plain.replace(delay=jnp.float32(-0.1)))
