"""The composite adaptation law: Lyapunov decrease, discretisations, the Riccati sign, singular B_hat."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.adaptation import (AdaptationConfig, AdaptationGains, adaptation_step, init_adaptation)
from magic_jax.control import control, init_controller
from magic_jax.laws import regularised_solve
from magic_jax.rollout import rollout
from tests.helpers import obs_of, ref_of, velocity_reference_fn, world_and_controller


def _run(T, dt, eta=0.6, key=7, tau_smooth=0.5, **kw):
    world, wp, cp = world_and_controller(eta=eta, dt=dt, **kw)
    ref = velocity_reference_fn(T, dt, v_range=(-1.0, 1.0), omega_range=(-1.0, 1.0),
                                tau_smooth=tau_smooth)(jax.random.key(key))
    traj = jax.jit(lambda cp: rollout(world, wp, cp, ref, jax.random.key(2), T))(cp)
    return cp, traj


SLOW_GAINS = dict(Q=1e-4, R=10.0, gamma0=0.1)  # weak prediction term, no escape within the runs below


@pytest.mark.parametrize("law,sign,gains", [
    ("full", -1, dict(Q=1.0)),            # eq:adapt_law_new, Kalman-Bucy sign, paper's Q and R
    ("full", -1, SLOW_GAINS),             # ... where the tracking term matters (a flipped sign would show)
    ("diagonal", +1, SLOW_GAINS),         # Theorem 1 as typeset
    ("diagonal", -1, SLOW_GAINS),
])
def test_lyapunov_function_non_increasing(law, sign, gains):
    """V = s's + theta_tilde' Gamma^-1 theta_tilde (Theorem 1) along a noise-free run with lambda = 0."""
    eta, dt, T = 0.6, 0.002, 10000
    cp, traj = _run(T, dt, eta=eta, law=law, gamma_sign=sign, lam=0.0, **gains)
    theta_true = (eta - 1.0) * np.asarray(cp.law.B).reshape(-1)  # constant Phi: theta = vec(B - B_n)
    s, theta, Gamma = (np.asarray(x, np.float64) for x in (traj.s, traj.theta, traj.Gamma))
    err = theta - theta_true
    V = np.sum(s**2, -1) + np.einsum("ti,ti->t", err, np.linalg.solve(Gamma, err[..., None])[..., 0])
    assert np.isfinite(V).all()
    increases = np.diff(V)
    # Non-increasing up to the O(dt^2) error of the discrete-time measurement of y.
    assert increases.max() <= 1e-5 * V[0], increases.max() / V[0]
    assert V[-1] < 0.6 * V[0]


@pytest.mark.parametrize("law,sign,gains", [("full", -1, {}), ("diagonal", -1, {}),
                                            ("full", +1, SLOW_GAINS), ("diagonal", +1, SLOW_GAINS)])
def test_discrete_and_euler_agree_at_small_dt(law, sign, gains):
    dt, T = 0.001, 5000
    _, exact = _run(T, dt, discretisation="exact", law=law, gamma_sign=sign, **gains)
    _, euler = _run(T, dt, discretisation="euler", law=law, gamma_sign=sign, **gains)
    scale = np.abs(np.asarray(exact.theta)).max()
    assert scale > 0.02  # theta really moved
    np.testing.assert_allclose(np.asarray(euler.theta), np.asarray(exact.theta), atol=0.01 * scale)
    np.testing.assert_allclose(np.asarray(euler.Gamma), np.asarray(exact.Gamma),
                               atol=0.01 * np.abs(np.asarray(exact.Gamma)).max())


@pytest.mark.parametrize("law", ["full", "diagonal"])
def test_euler_fails_and_exact_converges_at_20hz_with_paper_gains(law):
    """dt = 0.05 s, gains of tab:control_coeffs_sim, Kalman sign: Euler blows up, the discrete form converges.

    The references are the paper's random piecewise-constant velocities (smoothed over one control period
    only): when u jumps while Gamma is large, dt Gamma M exceeds 2 and Euler's update overshoots. With
    references smoothed over 0.5 s Euler happens to survive these gains; the exact form is fine either way.
    """
    eta, dt, T = 0.6, 0.05, 2400
    cp, exact = _run(T, dt, eta=eta, law=law, discretisation="exact", tau_smooth=0.05)
    _, euler = _run(T, dt, eta=eta, law=law, discretisation="euler", tau_smooth=0.05)
    target = (eta - 1.0) * np.asarray(cp.law.B)
    th_euler = np.asarray(euler.theta)
    blew_up = (~np.isfinite(th_euler)).any() or np.abs(th_euler).max() > 100 * np.abs(target).max()
    assert blew_up, np.abs(th_euler).max()
    assert np.isfinite(np.asarray(exact.theta)).all()
    final = np.asarray(exact.phi_theta[-1])
    np.testing.assert_allclose(final, target, atol=0.1 * np.abs(target).max())


def _scalar_problem(sign, gamma_max=jnp.inf):
    """One parameter, constant regressor h = 1: gamma_dot = q + sign gamma^2 / r (lambda = 0)."""
    gains = AdaptationGains(gamma0=jnp.array([[0.01]]), Q=jnp.array([[1.0]]), R=jnp.array([[0.1]]),
                            lam=jnp.asarray(0.0), gamma_max=jnp.asarray(gamma_max))
    config = AdaptationConfig(law="full", gamma_sign=sign, discretisation="exact")
    H = jnp.ones((1, 1))
    return gains, config, H


def _gamma_path(sign, dt, T, gamma_max=jnp.inf, law="full"):
    gains, config, H = _scalar_problem(sign, gamma_max)
    config = config.replace(law=law)
    state = init_adaptation(jnp.zeros(1), gains)

    def step(st, _):
        st = adaptation_step(st, H, jnp.zeros(1), H, jnp.zeros(1), dt, gains, config, jnp.zeros(1))
        return st, st.Gamma[0, 0]

    _, g = jax.lax.scan(step, state, None, length=T)
    return np.asarray(g)


@pytest.mark.parametrize("law", ["full", "diagonal"])
def test_plus_sign_escapes_at_the_riccati_escape_time(law):
    """gamma_dot = q + gamma^2 c (c = h'R^-1 h) solves to sqrt(q/c) tan(sqrt(qc) t + atan(gamma0 sqrt(c/q)))."""
    q, c, g0, dt = 1.0, 10.0, 0.01, 1e-3
    t_escape = (np.pi / 2 - np.arctan(g0 * np.sqrt(c / q))) / np.sqrt(q * c)
    g = _gamma_path(+1, dt, int(2 * t_escape / dt), law=law)
    first_bad = np.argmax(~np.isfinite(g))
    assert not np.isfinite(g).all()
    assert abs(first_bad * dt - t_escape) < 0.02 * t_escape
    t = np.arange(first_bad) * dt + dt
    analytic = np.sqrt(q / c) * np.tan(np.sqrt(q * c) * t + np.arctan(g0 * np.sqrt(c / q)))
    early = t < 0.8 * t_escape
    np.testing.assert_allclose(g[:first_bad][early], analytic[early], rtol=0.02)


def test_minus_sign_converges_to_riccati_steady_state():
    """Kalman sign: Gamma -> the discrete Riccati fixed point at 20 Hz, and -> sqrt(q/c) as dt -> 0."""
    q, c = 1.0, 10.0
    dt = 0.05
    g = _gamma_path(-1, dt, 400)
    assert np.isfinite(g).all()
    # Fixed point of predict (P = G + q dt) then update (G = P r_d / (P + r_d)), r_d = 1 / (c dt).
    r_d = 1.0 / (c * dt)
    P = 0.5 * (q * dt + np.sqrt((q * dt) ** 2 + 4 * q * dt * r_d))
    np.testing.assert_allclose(g[-1], P - q * dt, rtol=1e-4)
    g_fine = _gamma_path(-1, 1e-4, 40000)
    np.testing.assert_allclose(g_fine[-1], np.sqrt(q / c), rtol=2e-3)


@pytest.mark.parametrize("law", ["full", "diagonal"])
def test_plus_sign_with_paper_gains_escapes_and_bound_keeps_it_bounded(law):
    dt, T = 0.05, 600
    _, free = _run(T, dt, law=law, gamma_sign=+1)
    Gf = np.asarray(free.Gamma)
    assert (~np.isfinite(Gf)).any() or np.abs(Gf).max() > 1e6
    gamma_max = 5.0
    _, bounded = _run(T, dt, law=law, gamma_sign=+1, gamma_max=gamma_max)
    Gb = np.asarray(bounded.Gamma, np.float64)
    assert np.isfinite(Gb).all()
    eig = np.linalg.eigvalsh(0.5 * (Gb + np.swapaxes(Gb, 1, 2)))
    assert eig.max() <= gamma_max * (1 + 1e-5)
    assert np.asarray(bounded.gamma_bounded).any()


def test_plus_sign_next_to_the_escape_is_taken_as_the_escape_and_the_bound_keeps_gamma_positive():
    """W = R/dt - H Gamma H' with lambda_min(W) = 1e-6 lambda_max(R/dt): the exact Gamma+ has an eigenvalue of about
    3e6 along Gamma's largest direction, whose float32 rounding swamps Gamma's small eigenvalues (0.01-0.03) in any
    rotated basis. The step is flagged as the escape (Gamma -> inf), and with gamma_max the bound gives an SPD Gamma
    (it once kept an eigenvalue of -0.25, found by tests/test_properties.py)."""
    from magic_jax.adaptation import gamma_measurement_update

    V, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(4, 4)))
    w = np.array([0.01, 0.02, 0.03, 3.0])
    Gamma = (V * w) @ V.T
    dt = 0.05
    c = np.sqrt((1.0 - 1e-6) / w[3])
    H = np.stack([c * V[:, 3], np.zeros(4)])                   # H Gamma H' = diag(1 - 1e-6, 0), R/dt = I
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    gains = lambda gamma_max: AdaptationGains(gamma0=f32(Gamma), Q=f32(1e-3 * np.eye(4)),  # noqa: E731
                                              R=f32(dt * np.eye(2)), lam=f32(0.0), gamma_max=f32(gamma_max))
    grown = Gamma + Gamma @ H.T @ np.linalg.solve(dt * np.eye(2) / dt - H @ Gamma @ H.T, H @ Gamma)
    assert np.linalg.eigvalsh(grown).max() > 1e6                # float64: the exact update is SPD and huge
    config = AdaptationConfig(law="full", gamma_sign=+1)
    G, escaped = jax.jit(lambda g: gamma_measurement_update(f32(Gamma), f32(H), f32(dt), g, config))(gains(jnp.inf))
    assert bool(escaped) and not np.isfinite(np.asarray(G)).any()
    state = init_adaptation(f32(np.zeros(4)), gains(5.0))
    new = jax.jit(lambda st, g: adaptation_step(st, f32(H), f32(np.zeros(2)), f32(H), f32(np.zeros(2)), f32(dt), g,
                                                config, f32(np.zeros(4))))(state, gains(5.0))
    eig = np.linalg.eigvalsh(np.asarray(new.Gamma, np.float64))
    assert bool(new.bounded) and eig.min() > 0 and eig.max() <= 5.0 * (1 + 1e-6)


@pytest.mark.parametrize("nudge", [0.0, 1e-7])
def test_near_singular_control_matrix_gives_finite_u_and_flag(nudge):
    dt, T = 0.05, 100
    world, wp, cp = world_and_controller(eta=1.0, dt=dt, adapt=False, u_min=-5.0, u_max=5.0)
    # theta0 = -vec(B_n) makes B_n + Phi theta_hat exactly zero (or 1e-7 away from it).
    theta0 = -np.asarray(cp.law.B).reshape(-1)
    theta0[0] += nudge
    cp = cp.replace(theta0=jnp.asarray(theta0, jnp.float32))
    state = init_controller(cp)
    u, _, info = control(cp, state, obs_of([0.3, -0.2]), ref_of([1.0, 0.5]))
    assert np.isfinite(np.asarray(u)).all() and bool(info.singular)
    ref = velocity_reference_fn(T, dt)(jax.random.key(0))
    traj = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(1), T))()
    assert np.isfinite(np.asarray(traj.u)).all() and np.isfinite(np.asarray(traj.pose)).all()
    assert np.asarray(traj.singular).all()
    # A healthy controller never sets it.
    _, _, cp_ok = world_and_controller(eta=1.0, dt=dt, adapt=False)
    ok = jax.jit(lambda: rollout(world, wp, cp_ok, ref, jax.random.key(1), T))()
    assert not np.asarray(ok.singular).any()


def test_regularised_solve_equals_solve_when_well_conditioned():
    rng = np.random.default_rng(0)
    B = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    r = rng.normal(size=3)
    x, flag = regularised_solve(jnp.asarray(B), jnp.asarray(r), 1e-3)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(B, r), rtol=1e-4)
    assert not bool(flag)


def test_input_limits_clip_and_flag():
    dt, T = 0.05, 100
    world, wp, cp = world_and_controller(eta=1.0, dt=dt, adapt=False, u_min=-0.2, u_max=0.2)
    ref = velocity_reference_fn(T, dt, v_range=(0.8, 1.0), start_from_rest=False)(jax.random.key(0))
    traj = jax.jit(lambda: rollout(world, wp, cp, ref, jax.random.key(1), T))()
    u = np.asarray(traj.u)
    assert np.abs(u).max() <= 0.2 + 1e-7
    assert np.asarray(traj.saturated).any()


def test_closed_form_2x2_solve_equals_the_svd_solve():
    """The 2 x 2 closed form against NumPy's float64 SVD: random, rank-deficient, near-singular, zero, diagonal.

    Where sigma_2 is resolvable in float32 the solutions agree. At sigma_2 = 0 the pairing of u_2 with v_2 (so the
    sign of the floored direction) is arbitrary in any SVD; there M x = U diag(sigma / max(sigma, floor)) U^T r
    and |x| still hold, and those are checked for every matrix.
    """
    rng = np.random.default_rng(3)
    floor = 1e-3
    mats = [rng.normal(size=(2, 2)) * 10.0 ** rng.uniform(-2, 1) for _ in range(300)]
    for _ in range(100):                      # rank one, then nudged to sigma_2 just below / above the floor
        U, _, Vt = np.linalg.svd(rng.normal(size=(2, 2)))
        s2 = rng.choice([0.0, 0.3 * floor, 3.0 * floor])
        mats.append(U @ np.diag([rng.uniform(0.5, 5.0), s2]) @ Vt)
    mats += [np.zeros((2, 2)), np.diag([3.8, 2.1]), np.diag([-3.8, 2.1]), np.array([[0.0, 1.0], [1.0, 0.0]])]
    Ms = np.stack(mats).astype(np.float32).astype(np.float64)     # exactly what the float32 solve sees
    rs = rng.normal(size=(len(mats), 2)).astype(np.float32).astype(np.float64)
    x, flag = jax.jit(jax.vmap(lambda M, r: regularised_solve(M, r, floor)))(
        jnp.asarray(Ms, jnp.float32), jnp.asarray(rs, jnp.float32))
    n_direct = 0
    for M, r, xi, fi in zip(Ms, rs, np.asarray(x, np.float64), np.asarray(flag)):
        U, sig, Vt = np.linalg.svd(M)
        fl = np.maximum(sig, floor)
        bound = 1e-5 * np.linalg.norm(r) * max(sig[0], floor) / fl[1] ** 2     # float32 error of the solve
        np.testing.assert_allclose(np.linalg.norm(xi), np.linalg.norm((U.T @ r) / fl), atol=bound + 1e-6)
        np.testing.assert_allclose(M @ xi, U @ (sig / fl * (U.T @ r)), atol=bound * max(sig[0], floor) + 1e-6)
        if sig[1] > 1e-5 * max(sig[0], floor):
            np.testing.assert_allclose(xi, Vt.T @ ((U.T @ r) / fl), atol=bound + 1e-6)
            n_direct += 1
        if abs(sig[1] - floor) > 1e-5 * sig[0]:
            assert bool(fi) == bool(sig[1] < floor)
    assert n_direct > 350
    # widely spread singular values, sigma_2 just above the floor: the small one must keep its relative accuracy
    for M in (np.diag([1e3, 1.2e-3]), np.array([[1e3, 1e-4], [0.0, 1.2e-3]]), np.diag([-40.0, 2e-3])):
        x, _ = regularised_solve(jnp.asarray(M, jnp.float32), jnp.array([0.3, -0.7]), floor)
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(M.astype(np.float32).astype(np.float64),
                                                                  [0.3, -0.7]), rtol=1e-4)
    # well conditioned: the plain inverse
    B = np.array([[3.0, -0.5], [1.0, 2.0]])
    np.testing.assert_allclose(np.asarray(regularised_solve(jnp.asarray(B), jnp.array([1.0, -2.0]), floor)[0]),
                               np.linalg.solve(B, [1.0, -2.0]), rtol=1e-5)


# ----------------------------------------------------------------------------------------------------
# Order of accuracy and what the exact discretisation buys


def _smooth_inputs(k=4, n=2, seed=0):
    """Time-varying regressor, residual of a drifting theta and tracking error, all smooth: t -> (H, y, H, s)."""
    rng = np.random.default_rng(seed)
    H0, H1, H2 = (jnp.asarray(rng.normal(size=(n, k))) for _ in range(3))
    theta = jnp.asarray(rng.normal(size=k))

    def inputs(t):
        H = H0 + H1 * jnp.sin(1.3 * t) + H2 * jnp.cos(0.7 * t)
        y = H @ (theta * (1.0 + 0.3 * jnp.sin(0.5 * t)))
        s = jnp.stack([0.2 * jnp.sin(t), 0.1 * jnp.cos(2.0 * t)])
        return H, y, H, s

    return inputs


def _order_problem(law, sign):
    # R large enough for the + sign not to escape within the horizon (Gamma grows from 1 to ~2).
    k = 4
    gains = AdaptationGains(gamma0=jnp.eye(k), Q=0.5 * jnp.eye(k), R=(0.5 if sign < 0 else 50.0) * jnp.eye(2),
                            lam=jnp.asarray(0.1), gamma_max=jnp.asarray(jnp.inf))
    return gains, AdaptationConfig(law=law, gamma_sign=sign), jnp.zeros(k)


def _continuous_reference(law, sign, T, dt):
    """The continuous law (theta_rate, gamma_rate) integrated by RK4 with the inputs evaluated in continuous time."""
    from magic_jax.adaptation import gamma_rate, theta_rate

    gains, config, prior = _order_problem(law, sign)
    inputs = _smooth_inputs()

    def f(z, t):
        H, y, H_t, s = inputs(t)
        return theta_rate(z[0], z[1], H, y, H_t, s, gains, prior), gamma_rate(z[1], H, gains, config)

    def rk4(z, i):
        t = i * dt
        plus = lambda d, h: jax.tree.map(lambda a, b: a + h * b, z, d)  # noqa: E731
        k1 = f(z, t)
        k2 = f(plus(k1, dt / 2), t + dt / 2)
        k3 = f(plus(k2, dt / 2), t + dt / 2)
        k4 = f(plus(k3, dt), t + dt)
        return jax.tree.map(lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4), z, k1, k2, k3, k4), None

    z, _ = jax.lax.scan(rk4, (prior, gains.gamma0), jnp.arange(int(round(T / dt))))
    return z


def _discrete(law, sign, discretisation, T, dt):
    """adaptation_step at period dt with the inputs sampled at the start of each period (as the controller holds
    them over the period)."""
    gains, config, prior = _order_problem(law, sign)
    config = config.replace(discretisation=discretisation)
    inputs = _smooth_inputs()

    def body(i, st):
        return adaptation_step(st, *inputs(i * dt), dt, gains, config, prior)

    st = jax.lax.fori_loop(0, jnp.round(T / dt).astype(jnp.int32), body, init_adaptation(prior, gains))
    return st.theta, st.Gamma


@pytest.mark.parametrize("law,sign", [("full", -1), ("full", +1), ("diagonal", -1), ("diagonal", +1)])
def test_exact_and_euler_discretisations_are_both_first_order(law, sign):
    """The "exact" form solves each sub-step exactly (forgetting, then the Riccati update, for the step's frozen
    regressor) but splits the law and freezes its inputs over the step, so like Euler it is first order: the error
    at T = 2 s against an RK4 solution of the continuous law halves when dt halves (measured orders 0.98-1.04 for
    exact and 1.00-1.09 for Euler over dt = 20 ... 2.5 ms, in float64 so rounding does not floor the errors)."""
    T, dts = 2.0, (0.02, 0.01, 0.005, 0.0025)
    with jax.enable_x64(True):
        theta_ref, Gamma_ref = jax.jit(lambda: _continuous_reference(law, sign, T, 1e-4))()
        for discretisation in ("exact", "euler"):
            run = jax.jit(lambda dt: _discrete(law, sign, discretisation, T, dt))
            errors = []
            for dt in dts:
                theta, Gamma = run(jnp.asarray(dt))
                errors.append([np.abs(np.asarray(theta - theta_ref)).max(), np.abs(np.asarray(Gamma - Gamma_ref)).max()])
            errors = np.asarray(errors)
            order = np.log2(errors[:-1] / errors[1:])  # (halvings, [theta, Gamma])
            assert (errors[-1] < 5e-3).all(), (discretisation, errors)       # it converges ...
            assert (np.abs(order - 1.0) < 0.15).all(), (discretisation, order)  # ... at first order


# dt is an argument of the jitted step (a weak float32 scalar, as the Python float is eagerly): one compile per
# discretisation for every step size, where the eager step compiled its lax.cond anew for each dt
_jit_step = jax.jit(adaptation_step)


@pytest.mark.parametrize("law", ["full", "diagonal"])
def test_exact_step_keeps_gamma_positive_and_theta_contracting_at_any_step_size(law):
    """One prediction step (Kalman sign, lambda = 0, s = 0, no Q) from theta = 0 towards theta* = 1, at step sizes
    dt gamma M from 0.5 to 1000: the exact step keeps Gamma symmetric positive definite and moves theta towards
    theta* without overshoot; forward Euler loses Gamma's positivity once dt gamma M > 1 (gamma (1 - dt gamma M))
    and overshoots theta* by more than its distance once dt gamma M > 2."""
    k, gamma0, M = 2, 1.0, 1.0  # H = I, R = I: M = I
    gains = AdaptationGains(gamma0=gamma0 * jnp.eye(k), Q=jnp.zeros((k, k)), R=jnp.eye(k), lam=jnp.asarray(0.0),
                            gamma_max=jnp.asarray(jnp.inf))
    H, theta_star = jnp.eye(k), jnp.ones(k)
    for x in (0.5, 1.5, 3.0, 10.0, 1000.0):
        dt = x / (gamma0 * M)
        out = {}
        for disc in ("exact", "euler"):
            cfg = AdaptationConfig(law=law, gamma_sign=-1, discretisation=disc)
            st = _jit_step(init_adaptation(jnp.zeros(k), gains), H, H @ theta_star, H, jnp.zeros(k), dt, gains,
                           cfg, jnp.zeros(k))
            G = np.asarray(st.Gamma, np.float64)
            out[disc] = (np.linalg.eigvalsh(0.5 * (G + G.T)).min(), np.abs(np.asarray(st.theta) - 1.0).max(), G)
        eig, err, G = out["exact"]
        assert eig > 0 and np.allclose(G, G.T) and err < 1.0, (x, eig, err)
        np.testing.assert_allclose(G, gamma0 / (1 + x) * np.eye(k), rtol=1e-5)  # gamma+ = gamma / (1 + dt gamma M)
        eig_e, err_e, _ = out["euler"]
        assert (eig_e <= 0) == (x >= 1.0), (x, eig_e)
        assert (err_e >= 1.0) == (x >= 2.0), (x, err_e)


def test_forgetting_integral_does_not_underflow_for_tiny_lambda():
    """int_0^dt exp(-2 lam t) dt in float32 for lambda from 0 to 10, including lambda ~ 1e-37 where the closed form's
    2 lam dt underflows (it returned 0 there, dropping Q from the step)."""
    from magic_jax.adaptation import _forgetting_integral

    for dt in (1e-3, 0.05, 5.0):
        for lam in (0.0, 1e-44, 1e-38, 1e-37, 1e-30, 1e-12, 1e-3, 0.5, 10.0):
            want = dt if lam == 0 else -np.expm1(-2 * lam * dt) / (2 * lam)
            got = float(_forgetting_integral(jnp.float32(lam), jnp.float32(dt)))
            np.testing.assert_allclose(got, want, rtol=2e-6, err_msg=f"lambda {lam}, dt {dt}")
