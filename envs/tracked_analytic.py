"""The analytic tracked vehicle of `eq:dynamicsAB` driving over a terrain map.

Each terrain scales the control matrix, B = eta(terrain) B_n, with A unchanged (`sec:simulation`).
The map is a grid of cells (rows along inertial y, columns along inertial x, cell (0, 0) at ``origin``;
the convention of `magic_jax.vision.feature_map`);
each cell has a terrain id, and features per cell (any encoder). The features the robot sees are the
mean of the cells under its left and right tracks (`sec:offline_training_hardware`); eta is read at the
centre. Positions outside the map read the nearest edge cell, or, with ``wrap_map``, the map repeats
periodically (used for long data-collection drives that would otherwise leave the map).

Integration over one control period with u held: RK4 (``substeps`` steps) or forward Euler, for comparison.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import Obs
from magic_jax.vehicle import VehicleParams, nominal_matrices, tracked_vehicle_dynamics
from magic_jax.vision.feature_map import cell_index, features_under_robot

INTEGRATORS = ("rk4", "euler")


@struct.dataclass
class TerrainMap:
    terrain_ids: jnp.ndarray   # (Hm, Wm) int32
    features: jnp.ndarray      # (Hm, Wm, p) features per cell
    eta: jnp.ndarray           # (n_terrains,) B scaling per terrain id
    cell_size: jnp.ndarray = 1.0             # [m]
    origin: jnp.ndarray = struct.field(default_factory=lambda: jnp.zeros(2))  # [m] corner of cell (0, 0)


def uniform_terrain(eta: float = 1.0, feature_dim: int = 1, size_m: float = 1000.0) -> TerrainMap:
    """One terrain everywhere (a single cell covering a large square centred at 0)."""
    return TerrainMap(terrain_ids=jnp.zeros((1, 1), jnp.int32), features=jnp.ones((1, 1, feature_dim)),
                      eta=jnp.array([eta], jnp.float32), cell_size=jnp.asarray(size_m, jnp.float32),
                      origin=jnp.full(2, -size_m / 2))


def map_position(terrain: TerrainMap, xy: jnp.ndarray, wrap: bool) -> jnp.ndarray:
    """xy itself, or (``wrap``) xy folded onto the map so the terrain repeats periodically."""
    if not wrap:
        return xy
    size = jnp.array(terrain.terrain_ids.shape[::-1], jnp.float32) * terrain.cell_size
    return terrain.origin + jnp.mod(xy - terrain.origin, size)


def terrain_under(terrain: TerrainMap, xy: jnp.ndarray, wrap: bool = False) -> jnp.ndarray:
    """Terrain id of the cell containing xy (off-map positions read the border cell unless ``wrap``)."""
    rc = cell_index(terrain.terrain_ids.shape, map_position(terrain, xy, wrap), terrain.cell_size, terrain.origin)
    return terrain.terrain_ids[rc]


def features_under_tracks(terrain: TerrainMap, pose, half_track_width, wrap: bool = False):
    """Mean of the features of the cells under the left and right tracks (`sec:offline_training_hardware`)."""
    pose = jnp.concatenate([map_position(terrain, pose[:2], wrap), pose[2:]])
    return features_under_robot(terrain.features, pose, terrain.cell_size, terrain.origin, half_track_width)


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


class TrackedAnalyticWorld:
    """The analytic world; stateless, all numbers in ``TrackedWorldParams``."""

    n = 2
    m = 2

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
        k_noise, k_next = jax.random.split(state.key)
        noise = params.obs_noise_std * jax.random.normal(k_noise, (2,))
        return TrackedWorldState(q=z[:3], v=z[3:], noise=noise, key=k_next, k=state.k + 1)

    def observe(self, params: TrackedWorldParams, state: TrackedWorldState) -> Obs:
        t = params.terrain
        v = state.v + state.noise
        return Obs(pose=state.q, v=v, x=v,
                   features=features_under_tracks(t, state.q, params.half_track_width, self.wrap_map),
                   terrain=terrain_under(t, state.q[:2], self.wrap_map))


def block_layout(shape=(120, 240), blocks=(4, 6), n_terrains: int = 3, key=None) -> jnp.ndarray:
    """Terrain ids on a grid of rectangular blocks: (r + c) mod n_terrains, or random per block given a key.

    The default 4 x 6 blocks of 30 x 40 cells match the 4 x 6 tiling of feature images in `sec:simulation`.
    """
    rows, cols = shape
    br, bc = blocks
    if rows % br or cols % bc:
        raise ValueError(f"map shape {shape} must be divisible by blocks {blocks}")
    if key is None:
        ids = (jnp.arange(br)[:, None] + jnp.arange(bc)[None, :]) % n_terrains
    else:
        ids = jax.random.randint(key, (br, bc), 0, n_terrains)
    return jnp.repeat(jnp.repeat(ids, rows // br, axis=0), cols // bc, axis=1).astype(jnp.int32)


def one_hot_features(terrain_ids: jnp.ndarray, n_terrains: int) -> jnp.ndarray:
    """Per-cell one-hot terrain features (Hm, Wm, n_terrains): the simplest 'encoder', for tests and baselines."""
    return jax.nn.one_hot(terrain_ids, n_terrains, dtype=jnp.float32)
