"""The Ackermann car: the bicycle model against the paper's linearisation and textbook limits, and the lateral
law's closed loop (`magic_jax.ackermann`, `envs.ackermann_analytic`)."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs.ackermann_analytic import AckermannAnalyticWorld
from envs.terrain import uniform_terrain
from magic_jax.ackermann import (GRAVITY, CarParams, LateralLaw, axle_loads, bicycle_dynamics, cornering_stiffness,
                                 lateral_force, lateral_law, lateral_model, understeer_gradient, wheelbase)
from magic_jax.basis import constant_phi, regressor
from magic_jax.control import make_composite_controller
from magic_jax.reference import PositionGains, PositionReference, circle_trajectory
from magic_jax.rollout import run_monte_carlo

SYM = CarParams(l_f=0.265, l_r=0.265)


@struct.dataclass
class FlippedLateralLaw(LateralLaw):
    """The lateral law with the tracking term's sign of eq:s_traxxas as printed (H_track = -phi_1 u)."""

    def tracking_regressor(self, phi, u):
        return -regressor(phi, u)[:1]


@pytest.mark.parametrize("v_x", [0.8, 1.5, 3.0])
def test_jacobian_at_straight_driving_is_the_papers_linear_model(v_x):
    """d(v_y_dot, omega_dot)/d(v_y, omega, delta) at delta = v_y = omega = 0 equals A(v_x), B_n of
    eq:simplified_dynamics_traxxas for symmetric axles with C_y = C_f = C_r (rtol 1e-5)."""
    mu = 0.9

    def f(x, delta):
        return bicycle_dynamics(SYM, jnp.stack([v_x, x[0], x[1]]), delta, v_x, mu, mu)[1:]

    A_num = jax.jacfwd(f, 0)(jnp.zeros(2), 0.0)
    B_num = jax.jacfwd(f, 1)(jnp.zeros(2), 0.0)
    C_y = cornering_stiffness(SYM, mu, mu)[0]
    A, B = lateral_model(v_x, C_y, SYM.m, SYM.I_z, wheelbase(SYM))
    np.testing.assert_allclose(A_num, A, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(B_num, B[:, 0], rtol=1e-5)


def test_tyre_force_is_linear_for_small_slip_and_saturates_at_the_friction_limit():
    C, mu, F_z = 400.0, 0.55, 70.0
    small = 1e-3
    np.testing.assert_allclose(lateral_force(C, small, mu, F_z), C * small, rtol=1e-4)
    alpha = mu * F_z / C                                   # where the linear model reaches the limit
    assert lateral_force(C, alpha, mu, F_z) < 0.8 * C * alpha   # the linearisation is >20 % off there
    assert abs(lateral_force(C, 1.0, mu, F_z)) <= mu * F_z


def test_static_load_splits_as_l_r_over_L():
    car = CarParams()
    F_zf, F_zr = axle_loads(car)
    np.testing.assert_allclose(F_zf / (car.m * GRAVITY), car.l_r / wheelbase(car), rtol=1e-6)
    np.testing.assert_allclose(F_zf + F_zr, car.m * GRAVITY, rtol=1e-6)


def _steady(car, v_x, delta, mu_f, mu_r, T=4000, h=1e-3):
    """Steady (v_y, omega) of the bicycle at constant v_x and delta (explicit integration, v_x held)."""
    def step(x, _):
        d = bicycle_dynamics(car, jnp.stack([v_x, x[0], x[1]]), delta, v_x, mu_f, mu_r)[1:]
        return x + h * d, None
    x, _ = jax.lax.scan(step, jnp.zeros(2), None, length=T)
    return x


def test_steady_cornering_follows_the_understeer_gradient():
    """delta = L omega / v_x + K_us a_y with K_us = (m / L)(l_r / C_f - l_f / C_r), here with a grippier front."""
    car, mu_f, mu_r, delta = CarParams(), 0.9, 0.6, 0.01
    K = float(understeer_gradient(car, mu_f, mu_r))
    L = float(wheelbase(car))
    for v_x in (1.0, 2.5):
        _, omega = (float(x) for x in _steady(car, v_x, delta, mu_f, mu_r))
        predicted = delta / (L / v_x + K * v_x)           # omega from delta = L omega / v + K v omega
        np.testing.assert_allclose(omega, predicted, rtol=0.03)
    assert K < 0                                            # a grippier front oversteers
    np.testing.assert_allclose(understeer_gradient(SYM, 0.8, 0.8), 0.0, atol=1e-9)   # load-proportional C: neutral


def test_lateral_acceleration_saturates_at_mu_g():
    car, mu = CarParams(), 0.55
    v_y, omega = (float(x) for x in _steady(car, 3.0, 0.35, mu, mu))
    a_y = 3.0 * omega                                        # steady: v_y_dot = 0, so a_y = v_x omega
    assert a_y <= mu * GRAVITY * 1.001 and a_y > 0.8 * mu * GRAVITY


def _world(mu=0.9, dt=0.05, **kw):
    world = AckermannAnalyticWorld(dt=dt, **kw)
    p = world.default_params(uniform_terrain(), [mu])
    return world, p


def test_kinematic_limit_at_low_speed():
    world, p = _world()
    p = p.replace(init_speed=jnp.float32(0.1))
    s = world.reset(p, jax.random.key(0))
    step = jax.jit(world.step)     # one compile for the 40 steps (eagerly, each step compiled its lax.scan anew)
    for _ in range(40):
        s = step(p, s, jnp.array([0.1, 0.3]))
    np.testing.assert_allclose(s.v[2], s.v[0] * np.tan(0.3) / float(wheelbase(p.car)), rtol=0.02)


def _circle_controller(law, adapt=True, theta0=None, dt=0.05):
    basis = constant_phi(2, 1)
    return make_composite_controller(law, dt, basis, gamma0=1.5, Q=1.0, R=0.01, lam=0.05, theta0=theta0,
                                     adapt=adapt, u_min=-law.delta_max, u_max=law.delta_max)


_REFERENCES = {}   # one make_reference per circle, so runs of the same circle share one compiled loop


def _circle(world, p, cp, n_steps=400, seeds=2, radius=2.0, speed=1.5):
    if (radius, speed) not in _REFERENCES:
        ref = PositionReference(trajectory=circle_trajectory(jnp.zeros(2), radius, speed), gains=PositionGains())
        _REFERENCES[radius, speed] = lambda k: ref
    p = p.replace(init_pose=jnp.array([radius, 0.0, jnp.pi / 2]), init_speed=jnp.float32(speed),
                  init_noise=jnp.array([0.05, 0.05, 0.02]))
    keys = jax.random.split(jax.random.key(3), seeds)
    return run_monte_carlo(world, p, cp, _REFERENCES[radius, speed], keys, n_steps)


@pytest.mark.parametrize("dt, tau_delta, rates", [(0.005, 0.002, (0.95, 1.1)), (0.05, 0.02, (0.85, 1.6))])
def test_with_the_true_b_s_perp_decays_as_the_law_says(dt, tau_delta, rates):
    """Straight line, start 0.3 m off it, exact nominal model (symmetric car, the terrain's own C_y), no
    adaptation: s_perp_dot = -k_v s_perp, so |s_perp| decays as exp(-k_v t) with k_v = 1. With a 200 Hz loop and a
    2 ms steering servo the fitted rate is k_v within 10 % (1.025 measured); at the paper's 20 Hz with the default
    20 ms servo the input held over 50 ms (longer than the fast lateral time constants, 15-26 ms at 1.5 m/s)
    makes the decay faster (1.48 measured)."""
    from magic_jax.reference import line_trajectory

    world, p = _world(mu=0.9, dt=dt)
    car = SYM.replace(tau_delta=tau_delta, delta_rate=100.0)
    p = p.replace(car=car, init_pose=jnp.array([0.0, 0.3, 0.0]), init_speed=jnp.float32(1.5))
    ref = PositionReference(trajectory=line_trajectory(jnp.zeros(2), 0.0, 1.5), gains=PositionGains())
    cp = _circle_controller(lateral_law(car, 0.9), adapt=False, dt=dt)
    n = int(round(3.0 / dt))
    traj = run_monte_carlo(world, p, cp, lambda k: ref, jax.random.split(jax.random.key(0), 1), n)
    s = np.abs(np.asarray(traj.s)[0, :, 0])
    t = np.arange(n) * dt
    window = (t >= 0.25) & (t <= 2.0)
    assert (np.diff(s[window]) < 0).all()                     # monotone decay
    rate = -np.polyfit(t[window], np.log(s[window]), 1)[0]
    assert rates[0] < rate < rates[1]
    assert abs(np.asarray(traj.pose)[0, -1, 1]) < 0.1        # e_perp follows: the car is back on the line


def test_flipping_the_tracking_term_sign_destabilises_the_adaptation():
    """The nominal model believes concrete (mu 0.9) while the car is on mu 0.7, prediction term off (R huge): with
    the derived sign theta_hat lowers b_hat and s_perp settles near 0; with eq:s_traxxas's printed sign theta_hat
    runs the wrong way and the circle is lost."""
    world, p = _world(mu=0.7)
    world_p = p.replace(car=SYM)
    law = lateral_law(SYM, 0.9)
    out = {}
    for name, l in (("derived", law), ("printed", FlippedLateralLaw(**{f: getattr(law, f) for f in law.__dataclass_fields__}))):
        cp = make_composite_controller(l, 0.05, constant_phi(2, 1), gamma0=1.5, Q=1e-4, R=1e6, lam=0.0,
                                       u_min=-law.delta_max, u_max=law.delta_max)
        traj = _circle(world, world_p, cp, n_steps=600)
        out[name] = (np.abs(np.asarray(traj.s)[:, -200:, 0]).mean(), np.asarray(traj.theta)[:, -1, 0])
    assert out["printed"][0] > 20 * out["derived"][0] and out["derived"][0] < 0.05
    assert (out["derived"][1] < 0).all() and (out["printed"][1] > 0).all()


def test_adaptive_controllers_beat_pd_on_grass():
    world, p = _world(mu=0.45)
    law = lateral_law(CarParams(), 0.9)
    rms = {}
    for name, cp in (("pd", _circle_controller(law, adapt=False)), ("constant_phi", _circle_controller(law))):
        traj = _circle(world, p, cp, n_steps=800, seeds=3)
        e = np.asarray(traj.s)[..., 0]
        rms[name] = float(np.sqrt((e[:, 200:] ** 2).mean()))
    assert rms["constant_phi"] < rms["pd"]


def test_law_validation_names_the_field():
    from magic_jax.validation import validate_controller

    cp = _circle_controller(lateral_law(CarParams(), 0.9))
    with pytest.raises(ValueError, match="law.k_v"):
        validate_controller(cp.replace(law=cp.law.replace(k_v=jnp.float32(-1.0))))
    assert isinstance(cp.law, LateralLaw)


def test_slippery_front_widens_the_turn_and_slippery_rear_tightens_it():
    """Steady cornering at 2 m/s, delta = 0.15: ice (mu 0.1) under the front axle understeers (lower yaw rate, a
    wider circle), ice under the rear oversteers (higher yaw rate), against both axles on concrete."""
    car = CarParams()
    omega = {name: float(_steady(car, 2.0, 0.15, mu_f, mu_r)[1])
             for name, (mu_f, mu_r) in {"concrete": (0.9, 0.9), "ice_front": (0.1, 0.9),
                                        "ice_rear": (0.9, 0.1)}.items()}
    assert omega["ice_front"] < 0.8 * omega["concrete"]
    assert omega["ice_rear"] > 1.2 * omega["concrete"]


def test_constant_phi_theta_settles_and_e_perp_stays_inside_the_bound_of_collorary2():
    """Nominal C_y of concrete, car on mu 0.6 (a step change of C_y at t = 0): with constant Phi, theta_hat moves
    (b_hat falls) and settles, and at every step |e_perp(t)| <= exp(-k_p t)|e_perp(0)| + max_{tau <= t}|s(tau)| / k_p,
    the bound that s_perp = e_perp_dot + k_p e_perp gives (Theorem collorary2's first step)."""
    from magic_jax.ackermann import path_errors

    world, p = _world(mu=0.6)
    law = lateral_law(CarParams(), 0.9)
    traj = _circle(world, p, _circle_controller(law), n_steps=800, seeds=2, radius=3.0)
    theta = np.asarray(traj.theta)[..., 0]
    assert (theta[:, -1] < -1.0).all()                                   # b_hat lowered towards mu 0.6
    late = theta[:, -200:]
    assert (late.max(1) - late.min(1) < 0.1 * np.abs(theta[:, -1])).all()   # settled
    t = np.arange(800) * 0.05
    ref = circle_trajectory(jnp.zeros(2), 3.0, 1.5)
    _, v_d, _ = jax.vmap(ref.desired)(jnp.asarray(t))
    psi_d = jnp.arctan2(v_d[:, 1], v_d[:, 0])
    e = np.asarray(jax.vmap(jax.vmap(path_errors), in_axes=(0, 0, None))(jnp.asarray(traj.pose),
                                                                       jnp.asarray(traj.p_d), psi_d)[1])
    s = np.abs(np.asarray(traj.s)[..., 0])
    bound = np.exp(-t) * np.abs(e[:, :1]) + np.maximum.accumulate(s, axis=1) / 1.0 + 0.01   # k_p = 1
    assert (np.abs(e) <= bound).all()


def test_path_reference_puts_the_desired_frame_at_the_nearest_point_of_the_path():
    """PathReference on a 3 m circle, for poses up to 1 m off it and up to 0.3 rad of travel per step: p_d is the
    nearest point c + R (p - c) / |p - c|, e_par = 0, e_perp = R - |p - c| (left of a counter-clockwise path is
    inside), psi_d the tangent; ``replay`` gives the same tau as the closed loop's steps."""
    from magic_jax.ackermann import PathReference, path_errors

    R = 3.0
    ref = PathReference(trajectory=circle_trajectory(jnp.zeros(2), R, 2.0))
    rng = np.random.default_rng(0)
    angle = np.cumsum(rng.uniform(0.0, 0.3, 40))
    radius = R + rng.uniform(-1.0, 1.0, 40)
    poses = jnp.asarray(np.stack([radius * np.cos(angle), radius * np.sin(angle), angle + np.pi / 2], 1), jnp.float32)
    state, taus, step = ref.init(poses[0]), [], jax.jit(ref.step)
    for k, pose in enumerate(poses):
        sample, state = step(state, k, pose, 0.05)
        taus.append(float(state.tau))
        e_par, e_perp = path_errors(pose, sample.p_d, sample.psi_d)
        np.testing.assert_allclose(sample.p_d, R * np.array([np.cos(angle[k]), np.sin(angle[k])]), atol=1e-4)
        np.testing.assert_allclose([float(e_par), float(e_perp)], [0.0, R - radius[k]], atol=1e-4)
        np.testing.assert_allclose(np.cos(sample.psi_d - angle[k] - np.pi / 2), 1.0, atol=1e-6)
        np.testing.assert_allclose(sample.omega_d, 2.0 / R, rtol=1e-5)     # kappa |v_d|: the schedule's yaw rate
    np.testing.assert_allclose(ref.replay(poses), taus, rtol=1e-6)


def test_the_metrics_lateral_errors_are_the_geometry_of_the_reference_for_both_kinds():
    """``experiments.ackermann``'s compiled e_perp (one program per experiment, the reference an argument): for
    poses a known distance off a circle, e_perp = R - |p - c| with a PathReference (tau replayed) and in the frame
    of p_d(t) for a PositionReference, for two circles (different speeds: one compilation, different numbers);
    RMS and max follow, and the schedule lag is t_end - tau_end."""
    from experiments.ackermann import lateral_metrics, replayed_errors
    from magic_jax.ackermann import PathReference

    R, n_t, dt = 3.0, 40, 0.05
    rng = np.random.default_rng(1)
    compiled = replayed_errors._cache_size()
    for speed in (1.0, 2.0):
        angle = np.cumsum(rng.uniform(0.0, 0.3, (2, n_t)), axis=1)
        radius = R + rng.uniform(-1.0, 1.0, (2, n_t))
        poses = np.stack([radius * np.cos(angle), radius * np.sin(angle), angle + np.pi / 2], -1).astype(np.float32)
        traj_c = circle_trajectory(jnp.zeros(2), R, speed)
        ref = PathReference(trajectory=traj_c)
        p_d = R * np.stack([np.cos(angle), np.sin(angle)], -1)         # what the closed loop logged: nearest point
        fields = dict(pose=poses, p_d=p_d.astype(np.float32), v=np.zeros((2, n_t, 2), np.float32),
                      u=np.ones((2, n_t, 2), np.float32), terrain=np.zeros((2, n_t), np.int32))
        m, e_perp = lateral_metrics(SimpleNamespace(**fields), ref, dt)
        np.testing.assert_allclose(e_perp, R - radius, atol=1e-4)
        np.testing.assert_allclose(m["e_perp_rms"], np.sqrt(((R - radius) ** 2).mean(1)), rtol=1e-3)
        np.testing.assert_allclose(m["e_perp_max"], np.abs(R - radius).max(1), rtol=1e-3)
        tau_end = angle[:, -1] * R / speed          # the schedule's time at the last projection (w = speed / R)
        np.testing.assert_allclose(m["schedule_lag_s"], (n_t - 1) * dt - tau_end, atol=1e-3)
        # the same poses against the time-parametrised circle: the frame at p_d(t), heading of v_d(t)
        t = np.arange(n_t) * dt
        w = speed / R
        p_t = R * np.stack([np.cos(w * t), np.sin(w * t)], -1)
        fields["p_d"] = np.broadcast_to(p_t, (2, n_t, 2)).astype(np.float32)
        _, e_time = lateral_metrics(SimpleNamespace(**fields), PositionReference(trajectory=traj_c, gains=PositionGains()), dt)
        psi_d = w * t + np.pi / 2
        d = poses[..., :2] - p_t
        np.testing.assert_allclose(e_time, -np.sin(psi_d) * d[..., 0] + np.cos(psi_d) * d[..., 1], atol=1e-4)
    assert replayed_errors._cache_size() == compiled + 1       # both circles: one compilation


def test_following_the_path_holds_3_m_s_on_grass_where_chasing_p_d_t_runs_away():
    """Uniform grass (mu 0.55), nominal model of concrete, 3 m circle at 3.0 m/s: a_y = 3.0 m/s^2, 55 % of mu g, a
    feasible circle. With the time-parametrised p_d(t) a car pushed outward by r must drive omega_d (R + r) to keep
    its angle, so its lateral demand omega_d^2 (R + r) grows with r; omega_d^2 = 1 1/s^2 = k_v k_p here, and with the
    tyre's nonlinearity there is no equilibrium: the speed law sits at |v_d| + dv_max and constant Phi's car leaves
    the circle. Following the path (PathReference) the speed command never exceeds |v_d| (no chase); nonlinear PD
    keeps a bounded offset (its b_hat is concrete's) and constant Phi adapts until the cross-track error is below
    5 cm (s_perp -> 0 as eq:s_traxxas says once theta_hat fits the grass)."""
    from magic_jax.ackermann import PathReference

    R, speed, n = 3.0, 3.0, 600
    world, p = _world(mu=0.55)
    p = p.replace(init_pose=jnp.array([R, 0.0, jnp.pi / 2]), init_speed=jnp.float32(speed),
                  init_noise=jnp.array([0.05, 0.05, 0.02]))
    law = lateral_law(CarParams(), 0.9)
    circle = circle_trajectory(jnp.zeros(2), R, speed)
    keys = jax.random.split(jax.random.key(3), 2)

    def run(make_reference, adapt):
        traj = run_monte_carlo(world, p, _circle_controller(law, adapt=adapt), make_reference, keys, n)
        cross = R - np.linalg.norm(np.asarray(traj.pose)[..., :2], axis=-1)    # distance to the circle, inside > 0
        return np.abs(cross), np.asarray(traj.u)[..., 0]

    time_ref = PositionReference(trajectory=circle, gains=PositionGains())
    cross, u_v = run(lambda k: time_ref, adapt=True)
    assert (cross.max(1) > R).all()                                      # left the circle
    np.testing.assert_allclose(u_v.max(1), speed + float(law.dv_max), atol=1e-3)   # chasing at the clip

    path_ref = PathReference(trajectory=circle)
    make_path = lambda k: path_ref          # one make_reference, so both controllers share one compiled loop
    for adapt, late_bound in ((False, 0.5 * R), (True, 0.05)):
        cross, u_v = run(make_path, adapt)
        assert (u_v <= speed + 1e-3).all()                               # never speeds up
        assert (cross.max(1) < 0.5 * R).all()
        assert (cross[:, 200:].max(1) < late_bound).all()               # after 10 s


def test_the_report_has_a_ceiling_section_only_where_the_ceiling_ran():
    """``oracles=[]`` leaves the ceiling's rows out of the summary: the report then has no ceiling section (it used
    to fail with a KeyError on 'oracle_phi'); with the rows it has one, with the ceiling's reductions."""
    from experiments.ackermann import _ceiling_text
    from experiments.harness import reductions_with_ceiling

    rng = np.random.default_rng(0)
    runs = {"pd": 0.3 + 0.01 * rng.random(6), "constant_phi": 0.08 + 0.01 * rng.random(6),
            "dnn_phi": 0.07 + 0.01 * rng.random(6), "oracle_phi": 0.05 + 0.01 * rng.random(6)}

    def circle(names):
        per = {n: runs[n] for n in names}
        return {"controllers": {n: {"e_perp_rms": {"median": float(np.median(v))}} for n, v in per.items()},
                "reductions_vs_pd": reductions_with_ceiling(per, "pd", "oracle_phi", n_boot=200),
                "reductions_vs_constant": reductions_with_ceiling(per, "constant_phi", "oracle_phi", n_boot=200)}

    assert _ceiling_text(circle(["pd", "constant_phi", "dnn_phi"])) == []
    text = "\n".join(_ceiling_text(circle(list(runs))))
    assert text.startswith("## Ceiling") and "oracle_phi" in text and "Against constant Phi" in text
