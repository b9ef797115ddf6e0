"""The Ackermann car in MuJoCo physics run by MJX (`assets/car.xml`), behind the `envs.base.World` interface.

The world input is the analytic car's, u = (u_v, delta_cmd). Every control step (20 Hz):

1. the steering command is clipped to +-``delta_max`` and rate-limited (``delta_rate``) into the bicycle angle
   delta, which Ackermann geometry turns into the inner and outer wheel angles
   (cot delta_o - cot delta_i = W / L, ``ackermann_angles``), the targets of the knuckles' position servos;
2. an electronic differential gives every wheel the surface speed it has when the car rolls without slip at
   u_v with steering delta (``wheel_speeds``), the targets of the four speed servos;
3. every wheel's contact friction and friction softness are written from the terrain under it (times an
   optional per-wheel factor, ``wheel_mu_scale``: ice under one axle, a fault, a randomised field);
4. the physics substeps run in a ``lax.scan``.

Cornering forces are not a tyre formula here: they emerge from the soft friction constraint of each sphere's
contact, so the effective cornering stiffness depends on speed and terrain and is identified from logs
(`experiments.sysid_car`), as the analytic model's C_y would be on hardware.

Observations as the analytic car's: pose (x, y, yaw), v = (v_x^B, v_y^B, omega) of the chassis (body frame,
plus optional Gaussian noise), x = (v_y^B, omega), the features under the car (mean of the cells under the
front and rear axle centres) and the terrain id under the chassis centre.
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.base import Obs
from envs.mjx_constants import control_substeps, name_id, wheel_pairs
from envs.mjx_import import mjx
from envs.mjx_scenes import Scene, finish_scene
from envs.mjx_tracked import _quat2mat
from envs.terrain import cell_index

ASSET_PATH = Path(__file__).resolve().parents[1] / "assets" / "car.xml"
FRONT_WHEELS = ("wfl", "wfr")      # geom, joint and drive actuator share the name
REAR_WHEELS = ("wrl", "wrr")
WHEELS = FRONT_WHEELS + REAR_WHEELS   # left, right per axle
STEER = ("steer_fl", "steer_fr")      # joint and position actuator share the name
_INITIAL_SINKAGE = 1e-3


@dataclasses.dataclass(frozen=True)
class CarIds:
    """Indices and geometry of one compiled car model."""

    chassis_body: int
    wheel_geoms: np.ndarray       # (4,) WHEELS order
    wheel_bodies: np.ndarray      # (4,)
    steer_actuators: np.ndarray   # (2,) left, right
    drive_actuators: np.ndarray   # (4,)
    pair_wheel: np.ndarray        # (npair,) which wheel each contact pair belongs to
    wheel_radius: float
    track_width: float            # W [m]
    l_f: float                    # [m] centre of mass to front axle
    l_r: float                    # [m] centre of mass to rear axle
    mass: float
    I_z: float                    # [kg m^2] about the centre of mass
    wheel_offsets: np.ndarray     # (4, 3) wheel centres in the chassis frame


def resolve_car(model: mujoco.MjModel) -> CarIds:
    """Names, geometry and the whole car's mass, I_z and axle distances from the compiled model."""
    obj = mujoco.mjtObj
    geoms = np.array([name_id(model, obj.mjOBJ_GEOM, n) for n in WHEELS])
    bodies = np.array([int(model.geom_bodyid[g]) for g in geoms])
    chassis = name_id(model, obj.mjOBJ_BODY, "chassis")
    pair_wheel, _ = wheel_pairs(model, geoms)
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    com = d.subtree_com[chassis]
    R0 = d.xmat[chassis].reshape(3, 3)
    offsets = (d.xpos[bodies] - d.xpos[chassis]) @ R0
    I_z = 0.0
    for b in range(1, model.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        I_z += (R @ np.diag(model.body_inertia[b]) @ R.T)[2, 2] + model.body_mass[b] * (r[0] ** 2 + r[1] ** 2)
    com_x = (com - d.xpos[chassis]) @ R0[:, 0]
    return CarIds(
        chassis_body=chassis, wheel_geoms=geoms, wheel_bodies=bodies,
        steer_actuators=np.array([name_id(model, obj.mjOBJ_ACTUATOR, n) for n in STEER]),
        drive_actuators=np.array([name_id(model, obj.mjOBJ_ACTUATOR, n) for n in WHEELS]),
        pair_wheel=pair_wheel, wheel_radius=float(model.geom_size[geoms[0], 0]),
        track_width=float(offsets[0, 1] - offsets[1, 1]), l_f=float(offsets[0, 0] - com_x),
        l_r=float(com_x - offsets[2, 0]), mass=float(model.body_subtreemass[chassis]), I_z=float(I_z),
        wheel_offsets=np.asarray(offsets, np.float32))


def car_scene(terrain_map: np.ndarray | None = None, terrain_names=("concrete", "grass", "ice"),
              cell_size: float = 0.25, origin=None, encoder=None, image_seed: int = 0, images=None) -> Scene:
    """The car on flat ground with a terrain map (default: 20 m x 20 m of the first terrain, centred at 0)."""
    model = mujoco.MjModel.from_xml_path(str(ASSET_PATH))
    tm = np.zeros((80, 80), np.int32) if terrain_map is None else np.asarray(terrain_map)
    if origin is None:
        origin = (-tm.shape[1] * cell_size / 2, -tm.shape[0] * cell_size / 2) if tm.ndim == 2 else (0.0, 0.0)
    return finish_scene("car_flat", model, tuple(terrain_names), tm, cell_size, origin,
                        np.array([[0.0, 0.0, 1.0, 0.0]]), (0.0, 0.0, 0.0), encoder, image_seed, images)


def ackermann_angles(delta, L, W):
    """(delta_left, delta_right) of Ackermann geometry for the bicycle angle delta: both wheels' axles pass
    through the turn centre, so cot(delta_outer) - cot(delta_inner) = W / L (left is inner for delta > 0)."""
    t = jnp.tan(delta)
    return jnp.arctan(L * t / (L - 0.5 * W * t)), jnp.arctan(L * t / (L + 0.5 * W * t))


def wheel_speeds(u_v, delta, L, W):
    """(4,) surface speeds (front left, front right, rear left, rear right) of wheels rolling without slip when
    the rear axle centre moves at u_v and the car turns at omega = u_v tan(delta) / L."""
    omega = u_v * jnp.tan(delta) / L
    rl, rr = u_v - 0.5 * W * omega, u_v + 0.5 * W * omega
    sign = jnp.where(u_v < 0, -1.0, 1.0)
    fl, fr = sign * jnp.hypot(rl, omega * L), sign * jnp.hypot(rr, omega * L)
    return jnp.stack([fl, fr, rl, rr])


@struct.dataclass
class MjxCarParams:
    terrain_friction: jnp.ndarray   # (K,) Coulomb friction per terrain id
    terrain_shear: jnp.ndarray      # (K,) [s] friction-constraint time constant per terrain id (softness)
    terrain_map: jnp.ndarray        # (Hm, Wm) int32
    feature_map: jnp.ndarray        # (Hm, Wm, p)
    cell_size: jnp.ndarray
    origin: jnp.ndarray             # (2,)
    init_pose: jnp.ndarray          # (3,)
    init_noise: jnp.ndarray         # (3,)
    init_speed: jnp.ndarray         # () [m/s] forward speed at reset (servos already at that speed)
    obs_noise_std: jnp.ndarray      # (3,) std of additive noise on the measured (v_x, v_y, omega)
    wheel_mu_scale: jnp.ndarray     # (4,) factor on each wheel's friction (1: the terrain's own)
    delta_max: jnp.ndarray          # () [rad] steering limit of the bicycle angle
    delta_rate: jnp.ndarray         # () [rad/s] steering rate limit
    tiles: jnp.ndarray | None = None  # (K, fh, fw, p) each terrain's feature image, to lay the map out anew per seed


@struct.dataclass
class MjxCarState:
    data: mjx.Data
    t: jnp.ndarray
    delta: jnp.ndarray   # () bicycle steering angle after the limits (the servos' target)
    noise: jnp.ndarray   # (3,) measurement noise of the current observation
    key: jax.Array


class MjxCarWorld:
    """The car in MJX on one scene; stateless, everything that varies lives in MjxCarParams."""

    m = 2

    def __init__(self, scene: Scene | None = None, dt: float = 0.05):
        scene = car_scene() if scene is None else scene
        substeps = control_substeps(scene.model, dt)
        self.scene, self.dt, self.substeps = scene, float(dt), substeps
        self.ids = resolve_car(scene.model)
        self.feature_dim = int(scene.feature_map.shape[-1])
        self.mj_model = scene.model
        self.model = mjx.put_model(scene.model)
        self._data0 = mjx.make_data(scene.model)
        self._pair_wheel = jnp.asarray(self.ids.pair_wheel)
        self._offsets = jnp.asarray(self.ids.wheel_offsets)
        self.L = self.ids.l_f + self.ids.l_r
        self._fields = jax.jit(self.contact_fields)

    # ------------------------------------------------------------------------------------- params
    def default_params(self, **overrides) -> MjxCarParams:
        s = self.scene
        if "terrain_map" in overrides and "feature_map" not in overrides:
            overrides["feature_map"] = s.feature_map_for(np.asarray(overrides["terrain_map"]))
        p = MjxCarParams(
            terrain_friction=jnp.asarray(s.friction), terrain_shear=jnp.asarray(s.shear),
            terrain_map=jnp.asarray(s.terrain_map, jnp.int32), feature_map=jnp.asarray(s.feature_map, jnp.float32),
            cell_size=jnp.float32(s.cell_size), origin=jnp.asarray(s.origin, jnp.float32),
            init_pose=jnp.asarray(s.start_pose, jnp.float32), init_noise=jnp.zeros(3, jnp.float32),
            init_speed=jnp.float32(0.0), obs_noise_std=jnp.zeros(3, jnp.float32),
            wheel_mu_scale=jnp.ones(4, jnp.float32), delta_max=jnp.float32(0.42), delta_rate=jnp.float32(4.0),
            tiles=jnp.asarray(s.feature_images, jnp.float32))
        p = p.replace(**{k: jnp.asarray(v) for k, v in overrides.items()})
        return self.validate_params(p)

    def validate_params(self, p: MjxCarParams) -> MjxCarParams:
        """Raise ValueError on bad concrete values (skipped for traced leaves); returns p."""
        from magic_jax.validation import check_nonnegative, check_positive

        if p.terrain_friction.shape[-1:] != p.terrain_shear.shape[-1:]:
            raise ValueError("terrain_friction and terrain_shear need one entry per terrain")
        check_positive("terrain_friction", p.terrain_friction)
        min_tc = 2 * float(self.mj_model.opt.timestep)
        sh = p.terrain_shear
        if not isinstance(sh, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(sh) & (sh >= min_tc - 1e-9))):
            raise ValueError(f"terrain shear time constants must be >= 2 physics timesteps ({min_tc} s), "
                             f"got {np.asarray(sh)}")
        tm = p.terrain_map
        if not jnp.issubdtype(tm.dtype, jnp.integer):
            raise ValueError(f"terrain_map must hold integer ids, got dtype {tm.dtype}")
        if not isinstance(tm, jax.core.Tracer) and (int(tm.min()) < 0 or int(tm.max()) >= p.terrain_friction.shape[-1]):
            raise ValueError(f"unknown terrain id in terrain_map: ids span [{int(tm.min())}, {int(tm.max())}], "
                             f"but only {p.terrain_friction.shape[-1]} terrains have friction")
        if p.feature_map.shape[-3:-1] != tm.shape[-2:] or p.feature_map.shape[-1] != self.feature_dim:
            raise ValueError(f"feature_map {p.feature_map.shape} must be (Hm, Wm, {self.feature_dim}) for terrain_map "
                             f"{tm.shape}")
        if p.wheel_mu_scale.shape[-1:] != (4,):
            raise ValueError(f"wheel_mu_scale needs 4 entries (fl, fr, rl, rr), got shape {p.wheel_mu_scale.shape}")
        check_positive("wheel_mu_scale", p.wheel_mu_scale)
        check_positive("cell_size", p.cell_size)
        check_positive("delta_rate", p.delta_rate)
        check_positive("delta_max", p.delta_max)
        check_nonnegative("init_speed", p.init_speed)
        check_nonnegative("obs_noise_std", p.obs_noise_std)
        if p.init_pose.shape[-1:] != (3,) or p.init_noise.shape[-1:] != (3,):
            raise ValueError("init_pose and init_noise must have 3 entries (x, y, psi)")
        return p

    # ------------------------------------------------------------------------------- pieces of step
    def wheel_positions(self, qpos):
        """(4, 3) world positions of the wheel centres."""
        R = _quat2mat(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))
        return qpos[0:3] + self._offsets @ R.T

    def axle_points(self, qpos):
        """(2, 2) positions of the front and rear axle centres."""
        w = self.wheel_positions(qpos)[:, :2]
        return jnp.stack([w[:2].mean(0), w[2:].mean(0)])

    def _terrain(self, params, xy):
        r, c = cell_index(params.terrain_map.shape[-2:], xy, params.cell_size, params.origin)
        return params.terrain_map[r, c], params.feature_map[r, c]

    def contact_fields(self, params: MjxCarParams, qpos):
        """(pair_friction, pair_solreffriction) with each wheel's terrain friction (times wheel_mu_scale) and
        friction softness."""
        ids, _ = self._terrain(params, self.wheel_positions(qpos)[:, :2])
        mu = (params.terrain_friction[ids] * params.wheel_mu_scale)[self._pair_wheel]
        pf = self.model.pair_friction.at[:, 0].set(mu).at[:, 1].set(mu)
        tc = params.terrain_shear[ids][self._pair_wheel]
        return pf, jnp.stack([tc, jnp.ones_like(tc)], axis=-1)

    def steering(self, params: MjxCarParams, delta_prev, delta_cmd):
        """The bicycle angle after the steering limit and the rate limit over one control period."""
        cmd = jnp.clip(delta_cmd, -params.delta_max, params.delta_max)
        step = params.delta_rate * self.dt
        return delta_prev + jnp.clip(cmd - delta_prev, -step, step)

    def actuator_targets(self, u_v, delta):
        """ctrl vector: the knuckles' Ackermann angles and the four wheels' surface speeds."""
        W = self.ids.track_width
        dl, dr = ackermann_angles(delta, self.L, W)
        ctrl = jnp.zeros(self.mj_model.nu)
        ctrl = ctrl.at[self.ids.steer_actuators].set(jnp.stack([dl, dr]))
        return ctrl.at[self.ids.drive_actuators].set(wheel_speeds(u_v, delta, self.L, W))

    # ------------------------------------------------------------------------------------- World API
    def reset(self, params: MjxCarParams, key) -> MjxCarState:
        k_pose, k_next = jax.random.split(key)
        pose = params.init_pose + params.init_noise * jax.random.normal(k_pose, (3,))
        psi = pose[2]
        qpos = jnp.zeros(self.mj_model.nq).at[0:3].set(
            jnp.stack([pose[0], pose[1], self.ids.wheel_radius - _INITIAL_SINKAGE]))
        qpos = qpos.at[3:7].set(jnp.stack([jnp.cos(psi / 2), 0.0 * psi, 0.0 * psi, jnp.sin(psi / 2)]))
        v = params.init_speed
        qvel = jnp.zeros(self.mj_model.nv).at[0:2].set(v * jnp.stack([jnp.cos(psi), jnp.sin(psi)]))
        spin_dofs = jnp.asarray(self.mj_model.jnt_dofadr[self.mj_model.actuator_trnid[self.ids.drive_actuators, 0]])
        qvel = qvel.at[spin_dofs].set(v / self.ids.wheel_radius)
        act = jnp.zeros(self.mj_model.na)
        act_adr = jnp.asarray(self.mj_model.actuator_actadr[self.ids.drive_actuators])
        act = act.at[act_adr].set(v)
        ctrl = self.actuator_targets(v, jnp.zeros(()))
        d = self._data0.replace(qpos=qpos, qvel=qvel, act=act, ctrl=ctrl)
        return MjxCarState(data=d, t=jnp.zeros(()), delta=jnp.zeros(()), noise=jnp.zeros(3), key=k_next)

    def step(self, params: MjxCarParams, state: MjxCarState, u) -> MjxCarState:
        u = jnp.asarray(u)
        if u.shape != (2,):
            raise ValueError(f"u must have shape (2,) = (u_v, delta), got {u.shape}")
        delta = self.steering(params, state.delta, u[1])
        pf, srf = self.contact_fields(params, state.data.qpos)
        model = self.model.replace(pair_friction=pf, pair_solreffriction=srf)
        data = state.data.replace(ctrl=self.actuator_targets(u[0], delta))
        data, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, None, length=self.substeps)
        k_noise, k_next = jax.random.split(state.key)
        noise = params.obs_noise_std * jax.random.normal(k_noise, (3,))
        return MjxCarState(data=data, t=state.t + self.dt, delta=delta, noise=noise, key=k_next)

    def body_velocity(self, qpos, qvel):
        """(3,) true (v_x^B, v_y^B, omega) of the chassis."""
        R = _quat2mat(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))
        return jnp.stack([R[:, 0] @ qvel[0:3], R[:, 1] @ qvel[0:3], qvel[5]])

    def observe(self, params: MjxCarParams, state: MjxCarState) -> Obs:
        d = state.data
        R = _quat2mat(d.qpos[3:7] / jnp.linalg.norm(d.qpos[3:7]))
        pose = jnp.stack([d.qpos[0], d.qpos[1], jnp.arctan2(R[1, 0], R[0, 0])])
        v = self.body_velocity(d.qpos, d.qvel) + state.noise
        _, feats = jax.vmap(lambda xy: self._terrain(params, xy))(self.axle_points(d.qpos))
        terrain, _ = self._terrain(params, pose[:2])
        return Obs(pose=pose, v=v, x=v[1:], features=feats.mean(0), terrain=terrain)


def native_rollout(world: MjxCarWorld, params: MjxCarParams, us, key=None):
    """The same world in MuJoCo C (float64 `mujoco.mj_step`), for parity tests: the world's own reset, steering,
    actuator targets and contact fields (evaluated eagerly) are written into a copy of the MjModel every control
    step. Returns (poses (T+1, 3), vs (T+1, 3)) of true states."""
    us = np.asarray(us, np.float64)
    if us.ndim != 2 or us.shape[1] != 2:
        raise ValueError(f"us must have shape (T, 2), got {us.shape}")
    key = jax.random.PRNGKey(0) if key is None else key
    m = copy.deepcopy(world.mj_model)
    d = mujoco.MjData(m)
    st = world.reset(params, key)
    d.qpos[:], d.qvel[:], d.act[:] = (np.asarray(x, np.float64) for x in (st.data.qpos, st.data.qvel, st.data.act))
    mujoco.mj_forward(m, d)
    poses, vs = [], []

    def record():
        q = d.qpos[3:7] / np.linalg.norm(d.qpos[3:7])
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, q)
        R = R.reshape(3, 3)
        poses.append([d.qpos[0], d.qpos[1], np.arctan2(R[1, 0], R[0, 0])])
        vs.append([R[:, 0] @ d.qvel[0:3], R[:, 1] @ d.qvel[0:3], d.qvel[5]])

    record()
    delta = jnp.zeros(())
    for u in us:
        delta = world.steering(params, delta, jnp.float32(u[1]))
        pf, srf = world._fields(params, jnp.asarray(d.qpos, jnp.float32))
        m.pair_friction[:] = np.asarray(pf)
        m.pair_solreffriction[:] = np.asarray(srf)
        d.ctrl[:] = np.asarray(world.actuator_targets(jnp.float32(u[0]), delta))
        for _ in range(world.substeps):
            mujoco.mj_step(m, d)
        record()
    return np.array(poses), np.array(vs)
