"""The analytic Ackermann car (dynamic bicycle, `eq:dynamics_traxxas`) driving over a terrain map.

Each terrain has a friction coefficient mu; each axle reads the terrain under its own centre, so its
cornering stiffness C = mu C_S F_z and its friction limit mu F_z change when that axle crosses a boundary
(`magic_jax.ackermann`). The speed servo drives v_x towards u_v with time constant tau_v; the steering servo
follows the commanded angle (clipped to +-delta_max) with time constant tau_delta and a rate limit.

Integration over one control period with u held: RK4 with substeps of at most 5 ms, because the fast lateral
eigenvalue grows as 1 / v_x. Below ``v_blend[1]`` the lateral state relaxes towards the kinematic bicycle
(omega = v_x tan(delta) / L, v_y = l_r omega) with time constant ``tau_kin``, fully so below ``v_blend[0]``,
so starting from rest is well defined; above it the model is the dynamic one alone.

Observations: pose (x, y, psi), v = (v_x^B, v_y^B, omega) with additive Gaussian noise, x = (v_y^B, omega)
(the lateral subsystem of `eq:simplified_dynamics_traxxas`), the features under the car (mean of the cells
under the front and rear axle centres) and the terrain id under the centre of mass.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from envs import base
from envs.base import Obs
from envs.terrain import TerrainMap, cell_index, map_position, terrain_under
from magic_jax.ackermann import CarParams, bicycle_dynamics, kinematic_velocity

MAX_SUBSTEP_S = 0.005


@struct.dataclass
class CarWorldParams:
    car: CarParams
    terrain: TerrainMap          # ids and features per cell (its eta is unused)
    mu: jnp.ndarray              # (K,) friction coefficient per terrain id
    init_pose: jnp.ndarray       # (3,) x, y, psi at reset
    init_noise: jnp.ndarray      # (3,) std of Gaussian noise on init_pose
    init_speed: jnp.ndarray      # () v_x at reset [m/s]
    obs_noise_std: jnp.ndarray   # (3,) std of additive noise on the measured (v_x, v_y, omega)
    tiles: jnp.ndarray | None = None  # (K, h, w, p) each terrain's feature image, to lay the map out anew per seed


@struct.dataclass
class CarWorldState:
    q: jnp.ndarray       # (3,) pose
    v: jnp.ndarray       # (3,) true body velocity (v_x, v_y, omega)
    delta: jnp.ndarray   # () steering angle
    noise: jnp.ndarray   # (3,) measurement noise of the current observation
    key: jax.Array


class AckermannAnalyticWorld:
    """The analytic car; stateless, all numbers in ``CarWorldParams``. World input u = (u_v, delta_cmd)."""

    m = 2
    elementwise_step = True   # MAGIC_JAX_SMALL_OPS=1 steps it through magic_jax.small_ops (envs.base)

    def __init__(self, dt: float = 0.05, feature_dim: int = 1, wrap_map: bool = False, v_blend=(0.2, 0.5),
                 tau_kin: float = 0.05):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if not 0 <= v_blend[0] < v_blend[1]:
            raise ValueError(f"v_blend must be (low, high) with 0 <= low < high, got {v_blend}")
        self.dt, self.feature_dim, self.wrap_map = float(dt), int(feature_dim), bool(wrap_map)
        self.substeps = max(1, math.ceil(self.dt / MAX_SUBSTEP_S - 1e-9))
        self.v_blend, self.tau_kin = (float(v_blend[0]), float(v_blend[1])), float(tau_kin)

    def _static(self):
        return (self.dt, self.feature_dim, self.wrap_map, self.substeps, self.v_blend, self.tau_kin)

    # Equal settings, equal world (all numbers live in the params): runs share one compiled closed loop.
    def __eq__(self, other):
        return type(other) is type(self) and other._static() == self._static()

    def __hash__(self):
        return hash((type(self).__name__, self._static()))

    with_feature_dim = base.with_feature_dim   # every setting kept but feature_dim (envs.base)

    def default_params(self, terrain: TerrainMap, mu, car: CarParams | None = None) -> CarWorldParams:
        return CarWorldParams(car=CarParams() if car is None else car, terrain=terrain,
                              mu=jnp.asarray(mu, jnp.float32), init_pose=jnp.zeros(3), init_noise=jnp.zeros(3),
                              init_speed=jnp.float32(0.0), obs_noise_std=jnp.zeros(3))

    def validate_params(self, p: CarWorldParams) -> CarWorldParams:
        from magic_jax.validation import check_nonnegative, check_positive

        for name in ("m", "I_z", "l_f", "l_r", "C_S", "tau_v", "delta_max", "delta_rate", "tau_delta"):
            check_positive(f"car.{name}", getattr(p.car, name))
        check_positive("mu", p.mu)
        ids = jnp.asarray(p.terrain.terrain_ids)
        if int(ids.min()) < 0 or int(ids.max()) >= p.mu.shape[-1]:
            raise ValueError(f"terrain ids span [{int(ids.min())}, {int(ids.max())}] but mu has {p.mu.shape[-1]} "
                             f"entries")
        check_nonnegative("init_speed", p.init_speed)
        check_nonnegative("obs_noise_std", p.obs_noise_std)
        return p

    # ------------------------------------------------------------------------------------- pieces
    def axle_points(self, p: CarWorldParams, q):
        """(2, 2) positions of the front and rear axle centres."""
        h = jnp.stack([jnp.cos(q[2]), jnp.sin(q[2])])
        return jnp.stack([q[:2] + p.car.l_f * h, q[:2] - p.car.l_r * h])

    def axle_friction(self, p: CarWorldParams, q):
        """(mu_f, mu_r): the friction of the terrain under each axle."""
        pts = self.axle_points(p, q)
        ids = jax.vmap(lambda xy: terrain_under(p.terrain, xy, self.wrap_map))(pts)
        return p.mu[ids[0]], p.mu[ids[1]]

    def derivatives(self, p: CarWorldParams, z, u):
        """d/dt of z = (x, y, psi, v_x, v_y, omega, delta) with u = (u_v, delta_cmd) held."""
        q, v, delta = z[:3], z[3:6], z[6]
        mu_f, mu_r = self.axle_friction(p, q)
        dyn = bicycle_dynamics(p.car, v, delta, u[0], mu_f, mu_r)
        v_y_kin, omega_kin = kinematic_velocity(p.car, v[0], delta)
        lo, hi = self.v_blend
        w = jnp.clip((v[0] - lo) / (hi - lo), 0.0, 1.0)
        w = w * w * (3.0 - 2.0 * w)                                  # smoothstep
        relax = jnp.stack([v_y_kin - v[1], omega_kin - v[2]]) / self.tau_kin
        v_dot = jnp.concatenate([dyn[:1], w * dyn[1:] + (1.0 - w) * relax])
        c, s = jnp.cos(q[2]), jnp.sin(q[2])
        q_dot = jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
        cmd = jnp.clip(u[1], -p.car.delta_max, p.car.delta_max)
        delta_dot = jnp.clip((cmd - delta) / p.car.tau_delta, -p.car.delta_rate, p.car.delta_rate)
        return jnp.concatenate([q_dot, v_dot, delta_dot[None]])

    # ------------------------------------------------------------------------------------- World API
    def reset(self, p: CarWorldParams, key) -> CarWorldState:
        k_pose, k_next = jax.random.split(key)
        q = p.init_pose + p.init_noise * jax.random.normal(k_pose, (3,))
        return CarWorldState(q=q, v=jnp.stack([p.init_speed, 0.0 * p.init_speed, 0.0 * p.init_speed]),
                             delta=jnp.zeros(()), noise=jnp.zeros(3), key=k_next)

    def step(self, p: CarWorldParams, state: CarWorldState, u) -> CarWorldState:
        u = jnp.asarray(u)
        if u.shape != (2,):
            raise ValueError(f"u must have shape (2,) = (u_v, delta), got {u.shape}")
        h = self.dt / self.substeps

        def rk4(z, _):
            k1 = self.derivatives(p, z, u)
            k2 = self.derivatives(p, z + 0.5 * h * k1, u)
            k3 = self.derivatives(p, z + 0.5 * h * k2, u)
            k4 = self.derivatives(p, z + h * k3, u)
            return z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), None

        z = jnp.concatenate([state.q, state.v, state.delta[None]])
        z, _ = jax.lax.scan(rk4, z, None, length=self.substeps)
        k_noise, k_next = jax.random.split(state.key)
        noise = p.obs_noise_std * jax.random.normal(k_noise, (3,))
        return CarWorldState(q=z[:3], v=z[3:6], delta=z[6], noise=noise, key=k_next)

    def observe(self, p: CarWorldParams, state: CarWorldState) -> Obs:
        v = state.v + state.noise
        pts = self.axle_points(p, state.q)
        feats = jax.vmap(lambda xy: self._features_at(p, xy))(pts).mean(axis=0)
        return Obs(pose=state.q, v=v, x=v[1:], features=feats,
                   terrain=terrain_under(p.terrain, state.q[:2], self.wrap_map))

    def _features_at(self, p: CarWorldParams, xy):
        t = p.terrain
        rc = cell_index(t.terrain_ids.shape, map_position(t, xy, self.wrap_map), t.cell_size, t.origin)
        return t.features[rc]
