"""The analytic tracked vehicle of `eq:dynamicsAB` driving over a terrain map.

Each terrain scales the control matrix, B = eta(terrain) B_n, with A unchanged (`sec:simulation`).
The map is an `envs.terrain.TerrainMap`: a grid of cells (rows along inertial y, columns along inertial x,
cell (0, 0) at ``origin``), each with a terrain id and features (any encoder). The features the robot sees
are the mean of the cells under its left and right tracks (`sec:offline_training_hardware`); eta is read at
the centre. Positions outside the map read the nearest edge cell, or, with ``wrap_map``, the map repeats
periodically (used for long data-collection drives that would otherwise leave the map).

Integration over one control period with u held: RK4 (``substeps`` steps) or forward Euler, for comparison.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs import base
from envs.base import Obs
from envs.terrain import TerrainMap, features_under_tracks, terrain_under, uniform_terrain
from magic_jax.vehicle import VehicleParams, nominal_matrices, tracked_vehicle_dynamics

INTEGRATORS = ("rk4", "euler")


@struct.dataclass
class TrackedWorldParams:
    vehicle: VehicleParams
    terrain: TerrainMap
    start_box: jnp.ndarray      # (4,) x_min, x_max, y_min, y_max of random start positions
    obs_noise_std: jnp.ndarray  # (2,) std of additive noise on measured v
    half_track_width: jnp.ndarray = 0.25  # [m]


@struct.dataclass
class TrackedWorldState:
    q: jnp.ndarray      # (3,) pose
    v: jnp.ndarray      # (2,) true body velocity
    noise: jnp.ndarray  # (2,) measurement noise of the current observation
    key: jax.Array
    k: jnp.ndarray      # () step counter


def _draw_noise(std, key):
    k_noise, k_next = jax.random.split(key)
    return std * jax.random.normal(k_noise, (2,)), k_next


def _no_noise(std, key):
    """What ``_draw_noise`` gives for std = 0 (zeros), without drawing: no threefry per step in noise-free worlds.
    The key is not advanced; nothing but the noise reads it, so every output is the same."""
    return jnp.zeros(2, jnp.result_type(std, jnp.result_type(float))), key


class TrackedAnalyticWorld:
    """The analytic world; stateless, all numbers in ``TrackedWorldParams``."""

    n = 2
    m = 2
    elementwise_step = True   # MAGIC_JAX_SMALL_OPS=1 steps it through magic_jax.small_ops (envs.base)

    def __init__(self, dt: float = 0.05, integrator: str = "rk4", substeps: int = 2, feature_dim: int = 1,
                 wrap_map: bool = False):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.dt, self.integrator, self.substeps, self.feature_dim = float(dt), integrator, int(substeps), feature_dim
        self.wrap_map = bool(wrap_map)

    def _static(self):
        return (self.dt, self.integrator, self.substeps, int(self.feature_dim), self.wrap_map)

    # Two worlds with the same static settings are the same world (all numbers live in the params), so the one
    # closed-loop jit cache (`magic_jax.rollout`) compiles once for every scenario that differs only in params.
    def __eq__(self, other):
        return type(other) is type(self) and other._static() == self._static()

    def __hash__(self):
        return hash((type(self).__name__, self._static()))

    with_feature_dim = base.with_feature_dim   # every setting kept but feature_dim (envs.base)

    def default_params(self, terrain: TerrainMap | None = None, vehicle: VehicleParams | None = None,
                       ) -> TrackedWorldParams:
        terrain = uniform_terrain(feature_dim=self.feature_dim) if terrain is None else terrain
        return TrackedWorldParams(vehicle=VehicleParams() if vehicle is None else vehicle, terrain=terrain,
                                  start_box=jnp.array([-1.0, 1.0, -1.0, 1.0]), obs_noise_std=jnp.zeros(2))

    def validate_params(self, params: TrackedWorldParams) -> TrackedWorldParams:
        """Raise ``ValueError`` naming the field for bad vehicle constants or terrain; returns params."""
        from magic_jax.validation import validate_terrain, validate_vehicle

        validate_vehicle(params.vehicle)
        validate_terrain(params.terrain)
        return params

    def reset(self, params: TrackedWorldParams, key) -> TrackedWorldState:
        k_pos, k_psi, k_next = jax.random.split(key, 3)
        box = params.start_box
        xy = jax.random.uniform(k_pos, (2,), minval=box[jnp.array([0, 2])], maxval=box[jnp.array([1, 3])])
        psi = jax.random.uniform(k_psi, (), minval=-jnp.pi, maxval=jnp.pi)
        return TrackedWorldState(q=jnp.concatenate([xy, psi[None]]), v=jnp.zeros(2), noise=jnp.zeros(2),
                                 key=k_next, k=jnp.zeros((), jnp.int32))

    def true_control_matrix(self, params: TrackedWorldParams, q):
        """B = eta(terrain under the robot) B_n."""
        _, B_n = nominal_matrices(params.vehicle)
        eta = params.terrain.eta[terrain_under(params.terrain, q[:2], self.wrap_map)]
        return eta * B_n

    def step(self, params: TrackedWorldParams, state: TrackedWorldState, u) -> TrackedWorldState:
        A, _ = nominal_matrices(params.vehicle)
        B = self.true_control_matrix(params, state.q)
        x_icr = params.vehicle.x_icr

        def f(z):
            q_dot, v_dot = tracked_vehicle_dynamics(z[:3], z[3:], u, A, B, x_icr)
            return jnp.concatenate([q_dot, v_dot])

        z = jnp.concatenate([state.q, state.v])
        if self.integrator == "euler":
            z = z + self.dt * f(z)
        else:
            h = self.dt / self.substeps

            def rk4(z, _):
                k1 = f(z)
                k2 = f(z + 0.5 * h * k1)
                k3 = f(z + 0.5 * h * k2)
                k4 = f(z + h * k3)
                return z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), None

            z, _ = jax.lax.scan(rk4, z, None, length=self.substeps)
        noise, key = jax.lax.cond(jnp.any(params.obs_noise_std != 0), _draw_noise, _no_noise,
                                  params.obs_noise_std, state.key)
        return TrackedWorldState(q=z[:3], v=z[3:], noise=noise, key=key, k=state.k + 1)

    def observe(self, params: TrackedWorldParams, state: TrackedWorldState) -> Obs:
        t = params.terrain
        v = state.v + state.noise
        return Obs(pose=state.q, v=v, x=v,
                   features=features_under_tracks(t, state.q, params.half_track_width, self.wrap_map),
                   terrain=terrain_under(t, state.q[:2], self.wrap_map))

