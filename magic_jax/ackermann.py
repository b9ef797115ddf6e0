"""The Ackermann car: dynamic bicycle model, its linearised lateral model, path errors, and the adaptive lateral law.

Model (`eq:dynamics_traxxas`, the dynamic bicycle with separate axles l_f, l_r; L = l_f + l_r):

    m (v_x_dot - omega v_y) = F_x - F_yf sin(delta)
    m (v_y_dot + omega v_x) = F_yr + F_yf cos(delta)
    I_z omega_dot          = l_f F_yf cos(delta) - l_r F_yr

with slip angles alpha_f = delta - atan((v_y + l_f omega) / v_x), alpha_r = -atan((v_y - l_r omega) / v_x), and
lateral forces F_y = C alpha saturating smoothly at mu F_z (``lateral_force``), C = mu C_S F_z per axle
(cornering stiffness per unit load C_S). The drive force is the speed servo's, F_x = m (u_v - v_x) / tau_v, so
without cornering v_x_dot = -(v_x - u_v) / tau_v as the paper's speed model. With l_f = l_r = L / 2 and
C_f = C_r = C_y the Jacobian at delta = v_y = omega = 0 is the paper's `eq:simplified_dynamics_traxxas`
(``lateral_model``).

Lateral law (`eq:controller_traxxas_adapt`) on x = (v_y, omega) with u = delta:
s_perp = e_perp_dot + k_p e_perp, u = -b_hat^-1 (k_v s_perp - 2 C_y v_y / (m v_x) + v_x_dot psi_e - v_x omega_d
+ k_p e_perp_dot), b_hat = C_y / m + phi_1 theta_hat. With theta_tilde = theta_hat - theta this gives
s_perp_dot + k_v s_perp = -(phi_1 theta_tilde) u: the paper's `eq:s_traxxas` prints +, but the derivation
from the law gives -, the same sign as the tracked vehicle's closed loop, so the adaptation's tracking term
+Gamma H_track^T s with H_track = phi_1 u is the one that makes V = s^2 + theta_tilde' Gamma^-1 theta_tilde decrease
(tests/test_ackermann.py flips it and watches it fail).

Reference (``PathReference``): the desired frame D sits at the point of the desired path nearest the car (the
path parameter tau found by Newton's method, warm-started from the last step), not at the time-parametrised
p_d(t); D carries the desired motion of the trajectory at tau (v_d(tau), psi_d, omega_d = kappa |v_d|). So
e_par = 0, e_perp is the cross-track distance, and the speed law commands the path's own speed |v_d(tau)|. Why
(docs/ackermann.md): with p_d(t) a car pushed outward on a curve must speed up to keep its angle with the
reference, which raises its lateral acceleration demand to omega_d^2 (R + r) and pushes it further out. The
loop's gain is omega_d^2 / (k_v k_p) times the slope of the tyres' model error in a_y; omega_d^2 / (k_v k_p) = 1
at 3 m/s on the 3 m circle with the paper's gains, and there every controller ran away.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from magic_jax.basis import regressor
from magic_jax.interfaces import Obs, VehicleLaw
from magic_jax.reference import RefSample, path_yaw_rate
from magic_jax.vehicle import wrap_angle

GRAVITY = 9.81


@struct.dataclass
class CarParams:
    """Constants of the car; every field a leaf so sweeps can vmap over them.

    Defaults: the 1/5-scale set of the F1TENTH gym's vehicle model (m 15.32 kg, I_z 0.643 kg m^2, l_f 0.2725 m,
    l_r 0.2585 m, cornering stiffness per unit load 5.35 1/rad), a stand-in for the paper's X-Maxx-class car
    whose constants the paper does not give. tau_v, the steering limit and rate are ours.
    """

    m: jnp.ndarray = 15.32
    I_z: jnp.ndarray = 0.643
    l_f: jnp.ndarray = 0.2725
    l_r: jnp.ndarray = 0.2585
    C_S: jnp.ndarray = 5.35          # [1/rad] cornering stiffness per unit normal load
    tau_v: jnp.ndarray = 0.3         # [s] speed servo time constant
    delta_max: jnp.ndarray = 0.42    # [rad] steering limit
    delta_rate: jnp.ndarray = 4.0    # [rad/s] steering servo rate limit
    tau_delta: jnp.ndarray = 0.02    # [s] steering servo time constant (inside the rate limit)


def wheelbase(p: CarParams):
    return p.l_f + p.l_r


def axle_loads(p: CarParams):
    """Static normal loads (F_zf, F_zr) = m g (l_r, l_f) / L: the front carries l_r / L of the weight."""
    L = wheelbase(p)
    return p.m * GRAVITY * p.l_r / L, p.m * GRAVITY * p.l_f / L


def cornering_stiffness(p: CarParams, mu_f, mu_r):
    """(C_f, C_r) = mu C_S F_z per axle: a more slippery ground has a lower cornering stiffness."""
    F_zf, F_zr = axle_loads(p)
    return mu_f * p.C_S * F_zf, mu_r * p.C_S * F_zr


def slip_angles(v_x, v_y, omega, delta, l_f, l_r):
    """(alpha_f, alpha_r) of the dynamic bicycle model (v_x > 0)."""
    return delta - jnp.arctan2(v_y + l_f * omega, v_x), -jnp.arctan2(v_y - l_r * omega, v_x)


def lateral_force(C, alpha, mu, F_z):
    """F_y = C alpha for small alpha, saturating smoothly at the friction limit mu F_z (F_y = mu F_z tanh(...))."""
    limit = jnp.maximum(mu * F_z, 1e-9)
    return limit * jnp.tanh(C * alpha / limit)


def bicycle_dynamics(p: CarParams, v, delta, u_v, mu_f, mu_r):
    """(v_x_dot, v_y_dot, omega_dot) of `eq:dynamics_traxxas` for body velocity v = (v_x, v_y, omega)."""
    v_x, v_y, omega = v[0], v[1], v[2]
    F_zf, F_zr = axle_loads(p)
    C_f, C_r = cornering_stiffness(p, mu_f, mu_r)
    a_f, a_r = slip_angles(v_x, v_y, omega, delta, p.l_f, p.l_r)
    F_yf, F_yr = lateral_force(C_f, a_f, mu_f, F_zf), lateral_force(C_r, a_r, mu_r, F_zr)
    F_x = p.m * (u_v - v_x) / p.tau_v
    return jnp.stack([(F_x - F_yf * jnp.sin(delta)) / p.m + omega * v_y,
                      (F_yr + F_yf * jnp.cos(delta)) / p.m - omega * v_x,
                      (p.l_f * F_yf * jnp.cos(delta) - p.l_r * F_yr) / p.I_z])


def kinematic_velocity(p: CarParams, v_x, delta):
    """(v_y, omega) of the kinematic bicycle (no slip, reference point at the centre of mass):
    omega = v_x tan(delta) / L, v_y = l_r omega. The low-speed limit of the dynamic model."""
    omega = v_x * jnp.tan(delta) / wheelbase(p)
    return p.l_r * omega, omega


def lateral_model(v_x, C_y, m, I_z, L):
    """A(v_x) and B_n of `eq:simplified_dynamics_traxxas` on x = (v_y, omega), u = delta (symmetric axles)."""
    A = jnp.array([[-2.0 * C_y / (m * v_x), -v_x], [0.0 * v_x, -L**2 * C_y / (2.0 * v_x * I_z)]])
    B = jnp.array([[C_y / m], [L * C_y / (2.0 * I_z)]]) + 0.0 * v_x
    return A, B


def path_errors(pose, p_d, psi_d):
    """(e_par, e_perp) of `eq:e`: the position error p - p_d in the desired frame D (x along psi_d)."""
    d = pose[:2] - p_d
    c, s = jnp.cos(psi_d), jnp.sin(psi_d)
    return c * d[0] + s * d[1], -s * d[0] + c * d[1]


def lateral_error_rate(v_x, v_y, psi_e, psi_d_dot, e_par):
    """e_perp_dot of `eq:e_dot`: [sin psi_e, cos psi_e] . (v_x, v_y) - psi_d_dot e_par."""
    return jnp.sin(psi_e) * v_x + jnp.cos(psi_e) * v_y - psi_d_dot * e_par


def lateral_sliding_variable(e_perp_dot, e_perp, k_p):
    """s_perp = e_perp_dot + k_p e_perp."""
    return e_perp_dot + k_p * e_perp


@struct.dataclass
class LateralLaw(VehicleLaw):
    """`eq:controller_traxxas_adapt` for the steering on x = (v_y, omega), and a speed law for u_v.

    The nominal model is ``lateral_model`` at the measured v_x floored at ``v_min`` (A grows as 1 / v_x).
    b_hat = C_y / m + phi_1 theta_hat is floored at ``b_floor`` in magnitude with its sign kept, and the step
    flagged. World input: (u_v, delta).

    Speed law (ours; the paper gives none): u_v = |v_d| - k_s e_par, the correction clipped to +-``dv_max``.
    Use it with ``PathReference``: there D is the path point nearest the car, e_par = 0 up to the projection's
    residual, and u_v is the path's own speed |v_d(tau)|: the car never speeds up to make up a lag. With a
    time-parametrised reference (``magic_jax.reference.PositionReference``) the e_par term chases p_d(t) instead:
    a car pushed a distance r outward on a curve of radius R must drive omega_d (R + r) to keep its angle, so its
    lateral acceleration demand omega_d^2 (R + r) grows with r, and once omega_d^2 d(model error)/d(a_y) exceeds
    the lateral loop's stiffness k_v k_p there is no equilibrium (the car spirals out; docs/ackermann.md). The
    clip bounds that chase but cannot remove it.
    """

    C_y: jnp.ndarray       # [N/rad] nominal cornering stiffness per axle
    mass: jnp.ndarray      # [kg] (``m`` is the input size of every law)
    I_z: jnp.ndarray
    L: jnp.ndarray
    tau_v: jnp.ndarray     # speed servo time constant (for v_x_dot)
    k_p: jnp.ndarray = 1.0     # tab:control_coeffs_ackermann
    k_v: jnp.ndarray = 1.0     # tab:control_coeffs_ackermann (its k_d)
    k_s: jnp.ndarray = 1.0     # speed law gain (ours)
    dv_max: jnp.ndarray = 1.5  # [m/s] the speed law stays within |v_d| +- dv_max
    v_min: jnp.ndarray = 0.5   # [m/s] floor on v_x in the nominal model and the law
    b_floor: jnp.ndarray = 1.0  # floor on |b_hat| [m/s^2 per rad]
    delta_max: jnp.ndarray = 0.42

    def nominal_shapes(self):
        return (2, 2), (2, 1)

    def nominal(self, obs: Obs):
        return lateral_model(jnp.maximum(obs.v[0], self.v_min), self.C_y, self.mass, self.I_z, self.L)

    def errors(self, obs: Obs, ref):
        """(e_par, e_perp, psi_e, e_perp_dot) for this observation and reference sample."""
        e_par, e_perp = path_errors(obs.pose, ref.p_d, ref.psi_d)
        psi_e = wrap_angle(obs.pose[2] - ref.psi_d)
        return e_par, e_perp, psi_e, lateral_error_rate(obs.v[0], obs.v[1], psi_e, ref.omega_d, e_par)

    def speed_command(self, obs: Obs, ref):
        e_par, _, _, _ = self.errors(obs, ref)
        speed = jnp.linalg.norm(ref.v_d)
        return speed + jnp.clip(-self.k_s * e_par, -self.dv_max, self.dv_max)

    def control(self, obs: Obs, ref, B_hat):
        v_x = jnp.maximum(obs.v[0], self.v_min)
        v_y = obs.v[1]
        _, e_perp, psi_e, e_dot = self.errors(obs, ref)
        s = lateral_sliding_variable(e_dot, e_perp, self.k_p)
        v_x_dot = -(obs.v[0] - self.speed_command(obs, ref)) / self.tau_v
        r = (self.k_v * s - 2.0 * self.C_y * v_y / (self.mass * v_x) + v_x_dot * psi_e - v_x * ref.omega_d
             + self.k_p * e_dot)
        b_hat = B_hat[0, 0]
        small = jnp.abs(b_hat) < self.b_floor
        b_safe = jnp.where(small, jnp.where(b_hat < 0, -self.b_floor, self.b_floor), b_hat)
        return jnp.reshape(-r / b_safe, (1,)), jnp.reshape(s, (1,)), small

    def tracking_regressor(self, phi, u):
        """H_track = phi_1 u (1 x n_theta): s_perp tracks the lateral row only."""
        return regressor(phi, u)[:1]

    def world_input(self, obs: Obs, ref, u):
        return jnp.stack([self.speed_command(obs, ref), u[0]])

    def adaptive_input(self, obs: Obs, u_world):
        return u_world[1:2]

    def validate(self) -> None:
        from magic_jax.validation import check_positive

        for name in ("C_y", "mass", "I_z", "L", "tau_v", "k_p", "k_v", "k_s", "dv_max", "v_min", "b_floor", "delta_max"):
            check_positive(f"law.{name}", getattr(self, name))


def lateral_law(car: CarParams, mu_nominal: float, **gains) -> LateralLaw:
    """The law with the symmetric-axle C_y = mu C_S m g / 2 of the nominal terrain (float32 leaves)."""
    C_y = mu_nominal * car.C_S * car.m * GRAVITY / 2.0
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return LateralLaw(C_y=f(C_y), mass=f(car.m), I_z=f(car.I_z), L=f(wheelbase(car)), tau_v=f(car.tau_v),
                      delta_max=f(car.delta_max), **{k: f(v) for k, v in gains.items()})


@struct.dataclass
class PathRefState:
    tau: jnp.ndarray   # () path parameter of the car's projection (the trajectory's own time) [s]


@struct.dataclass
class PathReference:
    """Path following on the path of a time-parametrised ``trajectory`` (``desired(t) -> p_d, v_d, a_d``).

    Each step the path parameter tau of the point nearest the car is found by ``newton_steps`` Newton steps on
    g(tau) = (p_d(tau) - p) . v_d(tau) = 0, warm-started from the last step's tau (the car must start near
    p_d(0); the derivative |v_d|^2 + (p_d - p) . a_d is kept >= 0.1 |v_d|^2, so the step stays a descent step on
    the distance even beyond the centre of curvature). The sample is the trajectory's desired motion at tau:
    p_d(tau), v_d(tau), a_d(tau), psi_d = direction of v_d, omega_d = kappa |v_d| (``path_yaw_rate``), so
    e_par = 0, e_perp is the signed cross-track distance and psi_e the heading error to the path's tangent.
    v = (|v_d|, omega_d) is the scheduled body velocity; v_dot is not provided (zeros; the lateral law does not
    use it). tau drifts from t (a car outside the path progresses along it more slowly, one inside faster, and the
    speed servo loses speed in corners); nothing makes up that drift.
    """

    trajectory: Any
    newton_steps: int = struct.field(pytree_node=False, default=3)

    def init(self, pose):
        del pose
        return PathRefState(tau=jnp.zeros((), jnp.float32))

    def project(self, tau, p):
        """tau of the path point nearest p, from the guess tau (Newton)."""
        def newton(tau, _):
            p_d, v_d, a_d = self.trajectory.desired(tau)
            d = p_d - p
            speed2 = jnp.dot(v_d, v_d)
            h = jnp.maximum(speed2 + jnp.dot(d, a_d), 0.1 * speed2)
            return tau - jnp.dot(d, v_d) / jnp.maximum(h, 1e-9), None

        tau, _ = jax.lax.scan(newton, jnp.asarray(tau, jnp.float32), None, length=self.newton_steps)
        return tau

    def sample(self, tau) -> RefSample:
        p_d, v_d, a_d = self.trajectory.desired(tau)
        omega_d = path_yaw_rate(v_d, a_d)
        return RefSample(v=jnp.stack([jnp.linalg.norm(v_d), omega_d]), v_dot=jnp.zeros(2), p_d=p_d, v_d=v_d,
                         a_d=a_d, psi_d=jnp.arctan2(v_d[1], v_d[0]), omega_d=omega_d)

    def step(self, state: PathRefState, k, pose, dt):
        del k, dt
        tau = self.project(state.tau, pose[:2])
        return self.sample(tau), PathRefState(tau=tau)

    def replay(self, poses):
        """tau at every step of a logged pose sequence (T, 3): the projections the closed loop used."""
        def step(tau, pose):
            tau = self.project(tau, pose[:2])
            return tau, tau

        _, taus = jax.lax.scan(step, self.init(poses[0]).tau, poses)
        return taus


def understeer_gradient(p: CarParams, mu_f=1.0, mu_r=1.0):
    """K_us = (m / L)(l_r / C_f - l_f / C_r) [rad per m/s^2]: steady-state delta = L / R + K_us a_y."""
    C_f, C_r = cornering_stiffness(p, mu_f, mu_r)
    return p.m / wheelbase(p) * (p.l_r / C_f - p.l_f / C_r)

