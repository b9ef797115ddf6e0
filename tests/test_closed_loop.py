"""Closed-loop properties of eq:main_controller with composite adaptation on the analytic tracked model."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.basis import control_matrix_correction
from magic_jax.rollout import check_finite, monte_carlo, rollout, run_monte_carlo
from tests.helpers import velocity_reference_fn, world_and_controller


def test_s_decays_like_exp_A_minus_K_on_exact_model():
    """No disturbance, PD (theta = 0): s_dot = (A - K) s, so s(t) = exp((A - K) t) s(0) per component."""
    dt, T = 0.005, 2000
    # K large enough to dominate A, so a wrong K would show (A = -diag(2, 3.3) with the default vehicle).
    world, wp, cp = world_and_controller(eta=1.0, dt=dt, substeps=4, adapt=False, k_d=[2.0, 3.0])
    ref = velocity_reference_fn(T, dt, v_range=(0.5, 1.0), omega_range=(0.3, 0.8),
                                start_from_rest=False)(jax.random.key(3))
    traj = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(1), T))()
    s = np.asarray(traj.s)
    decay = np.diag(np.asarray(cp.law.A)) - np.asarray(cp.law.k_d)
    t = np.arange(T) * dt
    predicted = s[0] * np.exp(decay[None] * t[:, None])
    assert np.abs(s[0]).min() > 0.2  # the reference starts away from rest, so there is something to decay
    np.testing.assert_allclose(s, predicted, atol=0.01 * np.abs(s[0]).max())
    assert np.abs(s[-1]).max() < 1e-3 * np.abs(s[0]).max()


@pytest.mark.parametrize("law", ["diagonal", "full"])
def test_control_matrix_converges_to_eta_Bn(law):
    """Constant eta scaling B_n, constant Phi (truth in its span), random (persistently exciting) v_ref."""
    eta, dt, T = 0.6, 0.05, 3600
    world, wp, cp = world_and_controller(eta=eta, dt=dt, law=law, gamma_sign=-1, lam=0.0)
    ref = velocity_reference_fn(T, dt, v_range=(-1.0, 1.0), omega_range=(-1.0, 1.0))(jax.random.key(7))
    traj = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(2), T))()
    B_hat = np.asarray(cp.law.B + control_matrix_correction(traj.phi[-1], traj.theta[-1]))
    np.testing.assert_allclose(B_hat, eta * np.asarray(cp.law.B), atol=0.02 * np.abs(np.asarray(cp.law.B)).max())
    # and it got there: the error of the last 10 s is much smaller than that of the first 10 s
    err = np.abs(np.asarray(traj.phi_theta) - (eta - 1) * np.asarray(cp.law.B)).max(axis=(1, 2))
    assert err[-200:].max() < 0.1 * err[:200].max()


def test_same_key_same_rollout_bitwise_and_different_keys_differ():
    dt, T = 0.05, 200
    world, wp, cp = world_and_controller(eta=0.7, dt=dt)
    wp = wp.replace(obs_noise_std=jnp.array([0.01, 0.01]))
    make_ref = velocity_reference_fn(T, dt)
    keys = jax.random.split(jax.random.key(0), 3)
    a = run_monte_carlo(world, wp, cp, make_ref, keys, T)
    b = run_monte_carlo(world, wp, cp, make_ref, keys, T)
    for name in ("pose", "v", "u", "theta", "Gamma"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert not np.array_equal(np.asarray(a.pose[0]), np.asarray(a.pose[1]))
    c = run_monte_carlo(world, wp, cp, make_ref, jax.random.split(jax.random.key(1), 3), T)
    assert not np.array_equal(np.asarray(a.v), np.asarray(c.v))


def test_nan_report_names_seed_and_step():
    dt, T = 0.05, 100
    world, wp, cp = world_and_controller(eta=0.7, dt=dt)
    keys = jax.random.split(jax.random.key(0), 4)
    traj = jax.jit(lambda: monte_carlo(world, wp, cp, velocity_reference_fn(T, dt), keys, T))()
    check_finite(traj)  # a healthy run passes
    bad = traj.replace(u=traj.u.at[2, 37, 1].set(jnp.nan))
    with pytest.raises(FloatingPointError, match="seed 2 at step 37"):
        check_finite(bad)


def test_gain_sweep_equals_individual_runs():
    from magic_jax.rollout import gain_sweep, stack_params

    dt, T = 0.05, 150
    make_ref = velocity_reference_fn(T, dt)
    keys = jax.random.split(jax.random.key(0), 2)
    cps = [world_and_controller(eta=0.7, dt=dt, R=r)[2] for r in (0.1, 1.0, 10.0)]
    world, wp, _ = world_and_controller(eta=0.7, dt=dt)
    swept = jax.jit(lambda b: gain_sweep(world, wp, b, make_ref, keys, T))(stack_params(cps))
    assert swept.theta.shape[:3] == (3, 2, T)
    for i, cp in enumerate(cps):
        single = jax.jit(lambda cp: monte_carlo(world, wp, cp, make_ref, keys, T))(cp)
        np.testing.assert_allclose(np.asarray(swept.theta[i]), np.asarray(single.theta), rtol=1e-4, atol=1e-6)
    # different gains really give different adaptation
    assert not np.allclose(np.asarray(swept.theta[0]), np.asarray(swept.theta[2]))


def test_residual_filter_starts_at_the_first_measured_interval():
    """Exact model (true residual 0), filtered residual, vehicle already moving at t = 0: theta stays ~0."""
    from magic_jax.control import control, init_controller
    from tests.helpers import obs_of, ref_of

    _, _, cp = world_and_controller(eta=1.0, lpf_alpha=0.2)
    state = init_controller(cp)
    v = jnp.array([1.0, 0.3])
    v_ref = jnp.array([1.0, 0.3])
    A, B, dt = np.asarray(cp.law.A), np.asarray(cp.law.B), float(cp.dt)
    step = jax.jit(control)        # one compile for the 5 steps (eagerly, each step compiled its lax.cond anew)
    for _ in range(5):
        u, state, info = step(cp, state, obs_of(v), ref_of(v_ref))
        # the exact next velocity of v_dot = A v + B u with u held for dt (A diagonal)
        e = np.exp(np.diag(A) * dt)
        v = jnp.asarray(e * np.asarray(v) + (e - 1) / np.diag(A) * (B @ np.asarray(u)), jnp.float32)
    assert np.abs(np.asarray(state.adaptation.theta)).max() < 1e-3


def test_control_periods_stored_in_float32_are_accepted():
    dt, T = 0.1, 20
    world, wp, cp = world_and_controller(eta=0.7, dt=dt)
    run_monte_carlo(world, wp, cp, velocity_reference_fn(T, dt), jax.random.split(jax.random.key(0), 2), T)
