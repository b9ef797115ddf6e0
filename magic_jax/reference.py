"""References: desired pose and its derivatives, and reference velocities v_ref = (v_ref_x, omega_ref).

Two kinds, both pytrees with ``init(pose) -> ref_state`` and
``step(ref_state, k, pose, dt) -> (RefSample, ref_state)``:

* ``PositionReference``: a desired position trajectory p_d(t) turned into v_ref by the feedback laws
  `eq:v_I_error`, `eq:kinematic_angle` and `eq:psi_ref` (with the v_epsilon switch and psi wrapping).
  psi_ref_dot and v_ref_dot are backward differences over one control period, since v_ref contains
  feedback terms that exist only during execution (held at 0 on a step where eq:psi_ref switches branch).
* ``VelocityReference``: a precomputed v_ref(t) and v_ref_dot(t) (the simulation study's random
  piecewise-constant references, smoothed so the derivative exists); the desired pose is the reference
  velocity integrated from the start pose, which gives a position error for the RMSE metric.

Desired positions come from ``SinusoidTrajectory``: p_d(t) = p0 + v0 t + sum_j amp_j sin(freq_j t + phase_j),
which covers a line, a circle, a figure 8 and random smooth curves with one vmappable pytree.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from magic_jax.vehicle import wrap_angle


@struct.dataclass
class RefSample:
    """One step of a reference, passed whole to the control law (each law reads what it needs)."""

    v: jnp.ndarray        # (2,) v_ref = (v_ref_x, omega_ref) of the tracked velocity law
    v_dot: jnp.ndarray    # (2,) v_ref_dot
    p_d: jnp.ndarray      # (2,) desired position
    v_d: jnp.ndarray      # (2,) desired inertial velocity p_d_dot
    a_d: jnp.ndarray      # (2,) desired inertial acceleration p_d_ddot
    psi_d: jnp.ndarray    # () desired heading (direction of v_d)
    omega_d: jnp.ndarray  # () desired yaw rate psi_d_dot


def path_yaw_rate(v_d, a_d, eps: float = 1e-9):
    """psi_d_dot = (v_d x a_d) / |v_d|^2, the yaw rate of the direction of motion (0 where v_d = 0)."""
    speed2 = jnp.sum(v_d**2)
    return jnp.where(speed2 > eps, (v_d[0] * a_d[1] - v_d[1] * a_d[0]) / jnp.maximum(speed2, eps), 0.0)


@struct.dataclass
class SinusoidTrajectory:
    p0: jnp.ndarray     # (2,)
    v0: jnp.ndarray     # (2,)
    amp: jnp.ndarray    # (J, 2)
    freq: jnp.ndarray   # (J,)
    phase: jnp.ndarray  # (J, 2)

    def desired(self, t):
        """p_d, v_d, a_d at time t, shape (2,) each."""
        arg = self.freq[:, None] * t + self.phase
        p = self.p0 + self.v0 * t + jnp.sum(self.amp * jnp.sin(arg), axis=0)
        v = self.v0 + jnp.sum(self.amp * self.freq[:, None] * jnp.cos(arg), axis=0)
        a = -jnp.sum(self.amp * self.freq[:, None] ** 2 * jnp.sin(arg), axis=0)
        return p, v, a


def line_trajectory(start, heading, speed) -> SinusoidTrajectory:
    """A straight line from ``start`` along ``heading`` [rad] at ``speed`` [m/s]."""
    d = jnp.array([jnp.cos(heading), jnp.sin(heading)])
    return SinusoidTrajectory(p0=jnp.asarray(start, jnp.float32), v0=speed * d, amp=jnp.zeros((1, 2)),
                              freq=jnp.zeros(1), phase=jnp.zeros((1, 2)))


def circle_trajectory(center, radius, speed) -> SinusoidTrajectory:
    """A counter-clockwise circle starting at center + (radius, 0)... heading +y, at constant ``speed``."""
    w = speed / radius
    return SinusoidTrajectory(p0=jnp.asarray(center, jnp.float32), v0=jnp.zeros(2),
                              amp=jnp.full((1, 2), radius), freq=jnp.array([w]),
                              phase=jnp.array([[jnp.pi / 2, 0.0]]))


def figure8_trajectory(center, size, period) -> SinusoidTrajectory:
    """A figure 8 (lemniscate of Gerono): x = size sin(w t), y = size/2 sin(2 w t), w = 2 pi / period."""
    w = 2 * jnp.pi / period
    amp = jnp.array([[size, 0.0], [0.0, size / 2]])
    return SinusoidTrajectory(p0=jnp.asarray(center, jnp.float32), v0=jnp.zeros(2), amp=amp,
                              freq=jnp.array([w, 2 * w]), phase=jnp.zeros((2, 2)))


def random_smooth_trajectory(key, start, n_terms: int = 3, max_amp: float = 5.0, max_freq: float = 0.3,
                             ) -> SinusoidTrajectory:
    """A random smooth curve: sum of ``n_terms`` random sinusoids per axis, starting at ``start``."""
    k_amp, k_freq, k_phase = jax.random.split(key, 3)
    amp = jax.random.uniform(k_amp, (n_terms, 2), minval=0.2, maxval=1.0) * max_amp / n_terms
    freq = jax.random.uniform(k_freq, (n_terms,), minval=0.2, maxval=1.0) * max_freq
    phase = jax.random.uniform(k_phase, (n_terms, 2), maxval=2 * jnp.pi)
    p0 = jnp.asarray(start, jnp.float32) - jnp.sum(amp * jnp.sin(phase), axis=0)
    return SinusoidTrajectory(p0=p0, v0=jnp.zeros(2), amp=amp, freq=freq, phase=phase)


@struct.dataclass
class PositionGains:
    k_p: jnp.ndarray = struct.field(default_factory=lambda: jnp.array([0.8, 0.8]))  # diag K_p
    k_psi: jnp.ndarray = 2.3       # heading gain
    v_eps: jnp.ndarray = 1e-2      # [m^2/s^2] threshold on ||v_ref^I||^2 below which psi_ref = psi_d


def inertial_reference_velocity(p, p_d, v_d, k_p):
    """v_ref^I = v_d - K_p (p - p_d) of `eq:v_I_error`."""
    return v_d - k_p * (p - p_d)


def body_reference_speed(v_ref_inertial, psi):
    """v_ref_x = [cos psi, sin psi] . v_ref^I of `eq:v_I_error`."""
    return jnp.cos(psi) * v_ref_inertial[0] + jnp.sin(psi) * v_ref_inertial[1]


def heading_branch(v_ref_inertial, v_eps):
    """True where `eq:psi_ref` takes the direction of v_ref^I (||v_ref^I||^2 > v_eps)."""
    return jnp.sum(v_ref_inertial**2) > v_eps


def reference_heading(v_ref_inertial, psi_d, v_eps):
    """psi_ref of `eq:psi_ref`: direction of v_ref^I when ||v_ref^I||^2 > v_eps, else psi_d."""
    fast = heading_branch(v_ref_inertial, v_eps)
    return jnp.where(fast, jnp.arctan2(v_ref_inertial[1], v_ref_inertial[0]), psi_d)


def reference_yaw_rate(psi, psi_ref, psi_ref_dot, k_psi):
    """omega_ref = psi_ref_dot - k_psi wrap(psi - psi_ref) of `eq:kinematic_angle`."""
    return psi_ref_dot - k_psi * wrap_angle(psi - psi_ref)


@struct.dataclass
class PositionRefState:
    psi_ref_prev: jnp.ndarray
    v_ref_prev: jnp.ndarray
    fast_prev: jnp.ndarray  # which branch of eq:psi_ref the last step took
    started: jnp.ndarray


@struct.dataclass
class PositionReference:
    trajectory: SinusoidTrajectory
    gains: PositionGains
    # The run's clock against the trajectory's (a per-seed randomisation; None: the trajectory's clock, t = k dt).
    delay: jnp.ndarray | None = None        # () [s] p_d holds at p_d(0), at rest, this long, then starts
    time_scale: jnp.ndarray | None = None   # () the trajectory runs this many times as fast (v_d x s, a_d x s^2)

    def desired(self, t):
        """p_d, v_d, a_d and psi_d at run time t, on the reference's clock.

        With a ``delay`` the desired position holds at p_d(0) with v_d = a_d = 0 until t = delay, and psi_d is the
        direction the trajectory will start in; with a ``time_scale`` s, p_d(t) = p(s (t - delay)).
        """
        if self.delay is None and self.time_scale is None:
            p_d, v_d, a_d = self.trajectory.desired(t)
            return p_d, v_d, a_d, jnp.arctan2(v_d[1], v_d[0])
        delay = 0.0 if self.delay is None else self.delay
        s = 1.0 if self.time_scale is None else self.time_scale
        moving = t >= delay
        p_d, v, a = self.trajectory.desired(s * jnp.maximum(t - delay, 0.0))
        return (p_d, jnp.where(moving, s * v, 0.0), jnp.where(moving, s * s * a, 0.0),
                jnp.arctan2(v[1], v[0]))

    def init(self, pose):
        return PositionRefState(psi_ref_prev=jnp.zeros(()), v_ref_prev=jnp.zeros(2), fast_prev=jnp.asarray(False),
                                started=jnp.asarray(False))

    def step(self, state: PositionRefState, k, pose, dt):
        p_d, v_d, a_d, psi_d = self.desired(k * dt)
        v_ref_I = inertial_reference_velocity(pose[:2], p_d, v_d, self.gains.k_p)
        psi_ref = reference_heading(v_ref_I, psi_d, self.gains.v_eps)
        fast = heading_branch(v_ref_I, self.gains.v_eps)
        # A switch of eq:psi_ref's branch makes psi_ref jump; differencing the jump would put a 1/dt spike
        # into omega_ref (and 1/dt^2 into v_ref_dot), so the derivatives are held at 0 on that step.
        smooth = state.started & (fast == state.fast_prev)
        psi_ref_dot = jnp.where(smooth, wrap_angle(psi_ref - state.psi_ref_prev) / dt, 0.0)
        omega_ref = reference_yaw_rate(pose[2], psi_ref, psi_ref_dot, self.gains.k_psi)
        v_ref = jnp.stack([body_reference_speed(v_ref_I, pose[2]), omega_ref])
        v_ref_dot = jnp.where(smooth, (v_ref - state.v_ref_prev) / dt, jnp.zeros(2))
        new_state = PositionRefState(psi_ref_prev=psi_ref, v_ref_prev=v_ref, fast_prev=fast,
                                     started=jnp.asarray(True))
        return RefSample(v=v_ref, v_dot=v_ref_dot, p_d=p_d, v_d=v_d, a_d=a_d, psi_d=psi_d,
                         omega_d=path_yaw_rate(v_d, a_d)), new_state


def unicycle_step(pose, v, dt):
    """Exact pose after holding body velocity v = (v_x, omega) for dt (x_ICR = 0)."""
    x, y, psi = pose
    vx, w = v[0], v[1]
    small = jnp.abs(w * dt) < 1e-6
    w_safe = jnp.where(small, 1.0, w)
    dx_arc = vx / w_safe * (jnp.sin(psi + w * dt) - jnp.sin(psi))
    dy_arc = -vx / w_safe * (jnp.cos(psi + w * dt) - jnp.cos(psi))
    mid = psi + 0.5 * w * dt
    dx = jnp.where(small, vx * dt * jnp.cos(mid), dx_arc)
    dy = jnp.where(small, vx * dt * jnp.sin(mid), dy_arc)
    return jnp.array([x + dx, y + dy, psi + w * dt])


@struct.dataclass
class VelocityRefState:
    pose_d: jnp.ndarray  # (3,) desired pose: v_ref integrated from the start pose


@struct.dataclass
class VelocityReference:
    v: jnp.ndarray      # (T, n)
    v_dot: jnp.ndarray  # (T, n)

    def init(self, pose):
        return VelocityRefState(pose_d=jnp.asarray(pose, jnp.result_type(float)))  # float64 under x64

    def step(self, state: VelocityRefState, k, pose, dt):
        v, v_dot = self.v[k], self.v_dot[k]
        psi_d = state.pose_d[2]
        heading = jnp.stack([jnp.cos(psi_d), jnp.sin(psi_d)])
        normal = jnp.stack([-jnp.sin(psi_d), jnp.cos(psi_d)])
        sample = RefSample(v=v, v_dot=v_dot, p_d=state.pose_d[:2], v_d=v[0] * heading,
                           a_d=v_dot[0] * heading + v[0] * v[1] * normal, psi_d=psi_d, omega_d=v[1])
        return sample, VelocityRefState(pose_d=unicycle_step(state.pose_d, v, dt))


def random_velocity_reference(key, n_steps: int, dt: float, v_range=(0.0, 1.0), omega_range=(-0.5, 0.5),
                              segment_range=(2.0, 6.0), tau_smooth: float = 0.5, rest_s: float = 0.0,
                              start_from_rest: bool = True) -> VelocityReference:
    """Random piecewise-constant (v_x, omega) targets, smoothed by two cascaded first-order filters.

    Segment durations are uniform in ``segment_range`` [s]; each filter has time constant ``tau_smooth``
    and is integrated exactly for piecewise-constant input, so v_ref is C^1 and v_ref_dot is exact.
    The first ``rest_s`` seconds ask the vehicle to stand still (a robot waiting for its mission).
    With ``start_from_rest`` the filters start at 0, so v_ref starts where the vehicle starts (at rest)
    and is feasible; otherwise they start at the first target and v_ref jumps away from rest at t = 0.
    """
    n_seg = int(n_steps * dt / segment_range[0]) + 2
    k_len, k_v, k_w = jax.random.split(key, 3)
    lengths = jax.random.uniform(k_len, (n_seg,), minval=segment_range[0], maxval=segment_range[1])
    starts = jnp.cumsum(lengths) - lengths
    lo = jnp.array([v_range[0], omega_range[0]])
    hi = jnp.array([v_range[1], omega_range[1]])
    values = jnp.stack([jax.random.uniform(k_v, (n_seg,), minval=lo[0], maxval=hi[0]),
                        jax.random.uniform(k_w, (n_seg,), minval=lo[1], maxval=hi[1])], axis=-1)
    times = jnp.arange(n_steps) * dt
    seg = jnp.clip(jnp.searchsorted(starts, times, side="right") - 1, 0, n_seg - 1)
    target = jnp.where((times < rest_s)[:, None], 0.0, values[seg])
    a = jnp.exp(-dt / tau_smooth)
    # Exact discretisation of x1' = (u - x1)/tau, x2' = (x1 - x2)/tau for u held over dt (double pole).

    def step(carry, u):
        x1, x2 = carry
        x1n = a * x1 + (1 - a) * u
        x2n = a * x2 + (dt / tau_smooth) * a * (x1 - u) + (1 - a) * u
        return (x1n, x2n), (x2, (x1 - x2) / tau_smooth)

    init = (jnp.zeros(2), jnp.zeros(2)) if start_from_rest else (target[0], target[0])
    _, (v, v_dot) = jax.lax.scan(step, init, target)
    return VelocityReference(v=v, v_dot=v_dot)
