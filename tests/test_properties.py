"""Property-based tests (hypothesis): the velocity metrics, the controller step and both adaptation laws.

Inputs are drawn as arrays of fixed shapes (gains as unit numbers mapped onto their ranges, matrices from drawn
eigenvalues and rotations), so every example reuses one compiled function per law and sign. Counts: 100 metric
examples, 4 x 250 adaptation steps, 4 x 60 closed loops of 40 controller steps (1,340 examples, 10,600 steps
checked), about 25 s on two CPU cores, most of it the four closed-loop compilations.
"""
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from magic_jax import metrics
from magic_jax.report import metrics_table
from magic_jax.rollout import trajectory_metrics


def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=32)


# ----------------------------------------------------------------------------------------------------
# Velocity metrics: the linear [m/s] and angular [rad/s] errors apart, the combined one labelled

SEEDS, STEPS = 3, 40


@jax.jit
def _velocity_metrics(v, v_ref):
    return (metrics.velocity_rmse_linear(v, v_ref), metrics.velocity_rmse_angular(v, v_ref),
            metrics.velocity_rmse(v, v_ref))


@settings(max_examples=100, deadline=None)
@given(v=hnp.arrays(np.float32, (2, SEEDS, STEPS, 2), elements=floats(-3.0, 3.0)),
       car=hnp.arrays(np.float32, (2, SEEDS, STEPS, 3), elements=floats(-3.0, 3.0)))
def test_linear_and_angular_velocity_rmse_are_the_components_of_the_combined_one(v, car):
    """Tracked (v_x, omega) and car (v_x, v_y, omega) layouts: linear = RMSE of the translational components,
    angular = RMSE of omega, linear^2 + angular^2 = combined^2; changing omega's unit (rad/s -> deg/s) leaves the
    linear error exactly as it was and scales the angular one, while the combined one mixes both."""
    for (x, x_ref) in (v, car):
        e = x.astype(np.float64) - x_ref
        lin, ang, comb = (np.asarray(a, np.float64) for a in _velocity_metrics(x, x_ref))
        np.testing.assert_allclose(lin, np.sqrt((e[..., :-1] ** 2).sum(-1).mean(-1)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ang, np.sqrt((e[..., -1] ** 2).mean(-1)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(lin ** 2 + ang ** 2, comb ** 2, rtol=1e-4, atol=1e-6)
        deg = np.concatenate([x[..., :-1], x[..., -1:] * np.float32(180 / np.pi)], -1)
        deg_ref = np.concatenate([x_ref[..., :-1], x_ref[..., -1:] * np.float32(180 / np.pi)], -1)
        lin_d, ang_d, _ = (np.asarray(a, np.float64) for a in _velocity_metrics(deg, deg_ref))
        np.testing.assert_array_equal(lin_d, lin)
        np.testing.assert_allclose(ang_d, ang * 180 / np.pi, rtol=1e-4, atol=1e-4)


def test_trajectory_metrics_and_tables_report_linear_and_angular_errors_apart():
    """v_x off by 0.3 m/s, omega off by 0.4 rad/s throughout: 0.3 and 0.4 apart (the combined 0.5, labelled)."""
    v_ref = np.zeros((2, 50, 2), np.float32)
    v = v_ref + np.array([0.3, 0.4], np.float32)
    traj = types.SimpleNamespace(pose=np.zeros((2, 50, 3), np.float32), p_d=np.zeros((2, 50, 2), np.float32),
                                 v=jnp.asarray(v), v_ref=jnp.asarray(v_ref))
    m = trajectory_metrics(traj, 0.05)
    np.testing.assert_allclose(m["velocity_rmse_linear"], 0.3, rtol=1e-6)
    np.testing.assert_allclose(m["velocity_rmse_angular"], 0.4, rtol=1e-6)
    np.testing.assert_allclose(m["velocity_rmse"], 0.5, rtol=1e-6)
    stats = {"pd": {k: metrics.seed_statistics(np.asarray(a)) for k, a in m.items()}}
    head = metrics_table(stats).splitlines()[0]
    assert "velocity_rmse_linear [m/s]" in head and "velocity_rmse_angular [rad/s]" in head
    assert "combined" in metrics_table(stats, metrics=("position_rmse", "velocity_rmse")).splitlines()[0]


# ----------------------------------------------------------------------------------------------------
# The adaptation laws and the controller step with the guards on
#
# Ranges (inside what `magic_jax.validation.validate_controller` accepts): dt in [1 ms, 0.2 s]; lambda in [0, 1];
# gamma_max in [0.1, 1000]; Gamma (the state) SPD with eigenvalues in [1e-3, 1] gamma_max; Q SPD with eigenvalues
# in [1e-4, 10] (diagonal for the diagonal law, as validation requires); R SPD with eigenvalues in [1e-3, 10];
# theta in [-5, 5]^k, theta_prior in [-2, 2]^k, regressors in [-5, 5], residual in [-10, 10], s in [-3, 3].

K, N = 4, 2
LAW_SIGNS = [("full", -1), ("full", +1), ("diagonal", -1), ("diagonal", +1)]


def log_uniform(u, lo, hi):
    return lo * (hi / lo) ** u


def spd(eigenvalues, rotation_seed, diagonal=False):
    """V diag(eigenvalues) V' with V a rotation drawn from ``rotation_seed`` (an array of normals), float32."""
    w = np.asarray(eigenvalues, np.float64)
    if diagonal:
        return np.diag(w).astype(np.float32)
    V, _ = np.linalg.qr(np.asarray(rotation_seed, np.float64) + 1e-3 * np.eye(len(w)))
    return (0.5 * ((V * w) @ V.T + ((V * w) @ V.T).T)).astype(np.float32)


def unit(size):
    return uniform(size, 0.0, 1.0)


def uniform(size, lo, hi):
    return hnp.arrays(np.float64, size, elements=st.floats(lo, hi))


def check_gamma(G, gamma_max, law, where=""):
    """Gamma finite, symmetric (diagonal for the diagonal law), positive definite, eigenvalues <= gamma_max."""
    G = np.asarray(G, np.float64)
    assert np.isfinite(G).all(), f"{where}: Gamma not finite\n{G}"
    if law == "diagonal":
        assert (G == np.diag(np.diag(G))).all(), f"{where}: diagonal-law Gamma has off-diagonal entries\n{G}"
    assert np.abs(G - G.T).max() <= 1e-6 * np.abs(G).max(), f"{where}: Gamma not symmetric\n{G}"
    w = np.linalg.eigvalsh(0.5 * (G + G.T))
    assert w.min() > 0, f"{where}: Gamma not positive definite, eigenvalues {w}"
    assert w.max() <= gamma_max * (1 + 1e-5), f"{where}: Gamma above gamma_max = {gamma_max}: {w}"


def check_theta_step(theta, Gamma, H, y, H_t, s, dt, lam, Q, R, prior, theta_next, Gamma_next, where=""):
    """theta's step is within its trust region: after the exact forgetting (theta_m, Gamma_m), the prediction
    term moves theta to the minimiser of J(t) = |t - theta_m|^2_{Gamma_m^-1} + dt |y - H t|^2_{R^-1}, so
    J(theta_p) <= J(theta_m) = dt |y - H theta_m|^2_{R^-1}; then the tracking term adds dt Gamma+ H_t' s."""
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    theta, Gamma, H, y, H_t, s, dt, lam, Q, R, prior, theta_next, Gamma_next = map(
        f64, (theta, Gamma, H, y, H_t, s, dt, lam, Q, R, prior, theta_next, Gamma_next))
    assert np.isfinite(theta_next).all(), f"{where}: theta not finite: {theta_next}"
    decay = np.exp(-lam * dt)
    forget = dt if lam == 0 else -np.expm1(-2 * lam * dt) / (2 * lam)
    theta_m = prior + decay * (theta - prior)
    Gamma_m = decay ** 2 * Gamma + forget * Q
    track = dt * Gamma_next @ (H_t.T @ s)
    theta_p = theta_next - track
    R_inv = np.linalg.inv(R)

    def J(t):
        d = t - theta_m
        r = y - H @ t
        return d @ np.linalg.solve(Gamma_m, d) + dt * r @ R_inv @ r

    # float32 rounding of theta and of the tracking step (~1e-6 relative in each of the k entries) limits how well
    # J(theta_p) is known: an error d adds up to d' (Gamma_m^-1 + dt H' R^-1 H) d to J near its minimum, so both
    # terms of J's curvature count (with only the first, a step whose prediction term cancels its tracking term to
    # 3e-6 of 2.5 failed by J = 1.1e-11, all of it the residual term's rounding)
    scale = np.abs(theta_next).max() + np.abs(theta_m).max() + np.abs(track).max() + 1.0
    curvature = np.linalg.inv(Gamma_m) + dt * H.T @ R_inv @ H
    rounding = len(theta) * (1e-6 * scale) ** 2 * np.linalg.eigvalsh(0.5 * (curvature + curvature.T)).max()
    budget = J(theta_m)
    assert J(theta_p) <= budget * (1 + 1e-4) + 10 * rounding, f"{where}: theta left its trust region"


_ADAPTATION_STEPS = {}


def _adaptation_step_fn(law, sign):
    from magic_jax.adaptation import AdaptationConfig, adaptation_step

    if (law, sign) not in _ADAPTATION_STEPS:
        config = AdaptationConfig(law=law, gamma_sign=sign, discretisation="exact")
        _ADAPTATION_STEPS[law, sign] = jax.jit(
            lambda st, H, y, H_t, s, dt, gains, prior: adaptation_step(st, H, y, H_t, s, dt, gains, config, prior))
    return _ADAPTATION_STEPS[law, sign]


def _adaptation_case(law, sign, u, rot, theta, prior, H, y, H_t, s):
    from magic_jax.adaptation import AdaptationGains, AdaptationState

    diagonal = law == "diagonal"
    dt, lam, gamma_max = log_uniform(u[0], 1e-3, 0.2), u[1], log_uniform(u[2], 0.1, 1000.0)
    Gamma = spd(gamma_max * log_uniform(u[3:3 + K], 1e-3, 1.0), rot[0], diagonal)
    Q = spd(log_uniform(u[3 + K:3 + 2 * K], 1e-4, 10.0), rot[1], diagonal)
    R = spd(log_uniform(u[3 + 2 * K:3 + 2 * K + N], 1e-3, 10.0), rot[2][:N, :N])
    gains = AdaptationGains(gamma0=jnp.asarray(Gamma), Q=jnp.asarray(Q), R=jnp.asarray(R),
                            lam=jnp.float32(lam), gamma_max=jnp.float32(gamma_max))
    state = AdaptationState(theta=jnp.asarray(theta, jnp.float32), Gamma=jnp.asarray(Gamma),
                            bounded=jnp.asarray(False))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    new = _adaptation_step_fn(law, sign)(state, f32(H), f32(y), f32(H_t), f32(s), jnp.float32(dt), gains,
                                         f32(prior))
    where = f"{law} sign {sign}, dt {dt:.3g}, lambda {lam:.3g}, gamma_max {gamma_max:.3g}"
    check_gamma(new.Gamma, np.float32(gamma_max), law, where)
    check_theta_step(np.asarray(state.theta), Gamma, H.astype(np.float32), y.astype(np.float32),
                     H_t.astype(np.float32), s.astype(np.float32), np.float32(dt), np.float32(lam), Q, R,
                     prior.astype(np.float32), new.theta, new.Gamma, where)


ADAPTATION_EXAMPLES = 250  # per law and sign


@pytest.mark.parametrize("law,sign", LAW_SIGNS)
@settings(max_examples=ADAPTATION_EXAMPLES, deadline=None)
@given(u=unit(3 + 2 * K + N), rot=uniform((3, K, K), -2.0, 2.0), theta=uniform(K, -5.0, 5.0),
       prior=uniform(K, -2.0, 2.0), H=uniform((N, K), -5.0, 5.0), y=uniform(N, -10.0, 10.0),
       H_t=uniform((N, K), -5.0, 5.0), s=uniform(N, -3.0, 3.0))
def test_adaptation_step_keeps_gamma_spd_and_bounded_and_theta_in_its_trust_region(law, sign, u, rot, theta, prior,
                                                                                    H, y, H_t, s):
    """One exact step of either law with either sign from a state within the bound: Gamma stays finite, symmetric,
    positive definite and below gamma_max (the + sign's escape included), theta finite and in its trust region."""
    _adaptation_case(law, sign, u, rot, theta, prior, H, y, H_t, s)


# Closed loops of the tracked controller on a random terrain map (ranges in the test's docstring).

LOOP_STEPS, LOOP_DT, N_TERRAINS, MAP = 40, 0.05, 3, (4, 6)
_LOOPS = {}


def _loop_fn(law, sign):
    """A jitted closed loop for this law and sign, logging what each controller step used."""
    from envs.tracked_analytic import TrackedAnalyticWorld
    from magic_jax.control import control, init_controller

    if (law, sign) in _LOOPS:
        return _LOOPS[law, sign]
    world = TrackedAnalyticWorld(dt=LOOP_DT, feature_dim=N_TERRAINS, wrap_map=True)

    def run(wp, cp, reference, key):
        ws = world.reset(wp, key)

        def step(carry, k):
            ws, cs, rs = carry
            obs = world.observe(wp, ws)
            ref, rs = reference.step(rs, k, obs.pose, LOOP_DT)
            u, cs, info = control(cp, cs, obs, ref)
            out = dict(v=obs.v, u=u, s=info.s, phi=info.phi, theta=info.theta, Gamma=info.Gamma,
                       H_pred=cs.H_filt, y=cs.y_filt, singular=info.singular)
            return (world.step(wp, ws, u), cs, rs), out

        (ws, cs, _), out = jax.lax.scan(step, (ws, init_controller(cp), reference.init(ws.q)),
                                        jnp.arange(LOOP_STEPS))
        return out, cs.adaptation.theta, cs.adaptation.Gamma

    _LOOPS[law, sign] = (world, jax.jit(run))
    return _LOOPS[law, sign]


def _loop_case(law, sign, u, rot, ids, theta0, ref_u, seed):
    from envs.terrain import TerrainMap
    from magic_jax.basis import terrain_oracle_basis
    from magic_jax.control import make_controller
    from magic_jax.reference import VelocityReference
    from magic_jax.vehicle import VehicleParams, nominal_matrices

    world, run = _loop_fn(law, sign)
    diagonal = law == "diagonal"
    f32 = np.float32
    gamma_max, lam = f32(log_uniform(u[0], 0.1, 1000.0)), f32(u[1])
    gamma0 = spd(gamma_max * log_uniform(u[2:2 + K], 1e-3, 1.0), rot[0], diagonal)
    Q = spd(log_uniform(u[2 + K:2 + 2 * K], 1e-4, 10.0), rot[1], diagonal)
    R = spd(log_uniform(u[2 + 2 * K:4 + 2 * K], 1e-3, 10.0), rot[2][:N, :N])
    i = 4 + 2 * K
    k_d = log_uniform(u[i:i + 2], 0.01, 10.0)
    u_max = log_uniform(u[i + 2:i + 4], 0.2, 5.0)
    lpf_alpha, sigma_floor = 0.05 + 0.95 * u[i + 4], log_uniform(u[i + 5], 1e-4, 0.1)
    vehicle = VehicleParams(*(f32(x) for x in log_uniform(u[i + 6:i + 8], 0.1, 2.0)),
                            *(f32(x) for x in log_uniform(u[i + 8:i + 10], 0.2, 2.0)), x_icr=f32(0.0))
    eta, eta_model = log_uniform(u[i + 10:i + 13], 0.1, 2.0), log_uniform(u[i + 13:i + 16], 0.1, 2.0)
    noise = 0.05 * u[i + 16:i + 18]
    terrain_ids = np.minimum((ids * N_TERRAINS).astype(np.int32), N_TERRAINS - 1)
    terrain = TerrainMap(terrain_ids=jnp.asarray(terrain_ids),
                         features=jax.nn.one_hot(jnp.asarray(terrain_ids), N_TERRAINS, dtype=jnp.float32),
                         eta=jnp.asarray(eta, jnp.float32), cell_size=jnp.float32(2.0),
                         origin=jnp.array([-6.0, -4.0], jnp.float32))
    wp = world.default_params(terrain=terrain, vehicle=vehicle).replace(
        obs_noise_std=jnp.asarray(noise, jnp.float32), start_box=jnp.array([-3.0, 3.0, -2.0, 2.0], jnp.float32))
    A, B = nominal_matrices(vehicle)
    cp = make_controller(A, B, LOOP_DT, terrain_oracle_basis(B, jnp.asarray(eta_model, jnp.float32)), k_d,
                         gamma0, Q, R, lam, theta0, law=law, gamma_sign=sign, gamma_max=gamma_max, u_min=-u_max,
                         u_max=u_max, sigma_floor=sigma_floor, lpf_alpha=lpf_alpha)
    t = np.arange(LOOP_STEPS) * LOOP_DT
    a, b, w, phase = ref_u[0] * 2 - 1, ref_u[1], 0.2 + 2.8 * ref_u[2], 2 * np.pi * ref_u[3]
    reference = VelocityReference(v=jnp.asarray(a + b * np.sin(w * t[:, None] + phase), jnp.float32),
                                  v_dot=jnp.asarray(b * w * np.cos(w * t[:, None] + phase), jnp.float32))
    out, theta_end, Gamma_end = run(wp, cp, reference, jax.random.key(seed))
    out = jax.tree.map(np.asarray, out)
    where = f"{law} sign {sign}, gamma_max {gamma_max:.3g}, lambda {lam:.3g}"
    for name in ("v", "u", "s", "theta", "Gamma", "y", "H_pred"):
        assert np.isfinite(out[name]).all(), f"{where}: {name} not finite"
    assert (out["u"] >= -u_max.astype(f32)).all() and (out["u"] <= u_max.astype(f32)).all(), f"{where}: u off limits"
    thetas = np.concatenate([out["theta"], np.asarray(theta_end)[None]])
    Gammas = np.concatenate([out["Gamma"], np.asarray(Gamma_end)[None]])
    Q32, R32 = np.asarray(cp.adaptation.Q), np.asarray(cp.adaptation.R)
    for k in range(LOOP_STEPS + 1):
        check_gamma(Gammas[k], gamma_max, law, f"{where}, step {k}")
    for k in range(LOOP_STEPS):
        H_track = np.einsum("nmk,m->nk", out["phi"][k].astype(np.float64), out["u"][k])
        check_theta_step(thetas[k], Gammas[k], out["H_pred"][k], out["y"][k], H_track, out["s"][k], f32(LOOP_DT),
                         lam, Q32, R32, np.asarray(cp.theta_prior), thetas[k + 1], Gammas[k + 1],
                         f"{where}, step {k}")


LOOP_EXAMPLES = 60  # per law and sign, LOOP_STEPS controller steps each


@pytest.mark.parametrize("law,sign", LAW_SIGNS)
@settings(max_examples=LOOP_EXAMPLES, deadline=None)
@given(u=unit(22 + 2 * K), rot=uniform((3, K, K), -2.0, 2.0), ids=unit(MAP), theta0=uniform(K, -1.5, 1.5),
       ref_u=unit((4, 2)), seed=st.integers(0, 2 ** 31 - 1))
def test_controller_closed_loop_stays_finite_within_limits_and_bounds(law, sign, u, rot, ids, theta0, ref_u, seed):
    """The tracked controller (eq:main_controller with composite adaptation, exact discretisation) on the analytic
    vehicle over a random 3-terrain map, 2 s at 20 Hz: random vehicle (tau in [0.1, 2] s, gains in [0.2, 2]),
    terrain eta and the basis's (wrong) model of it in [0.1, 2], k_d in [0.01, 10], input limits in [0.2, 5],
    lpf_alpha in [0.05, 1], sigma_floor in [1e-4, 0.1], sensor noise up to 0.05, a random smooth reference with
    |v_ref| <= 2, gains as in the adaptation test. At every step: everything finite, u within its limits, Gamma
    symmetric positive definite and below gamma_max, and theta's step within its trust region."""
    _loop_case(law, sign, u, rot, ids, theta0, ref_u, seed)
