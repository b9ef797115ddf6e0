"""The GVR-Bot-like tracked vehicle in MuJoCo physics run by MJX, behind the `envs.base.World` interface.

Slip is not a scaling of B_n here: the controller's u = (u_v, u_omega) becomes left/right track speeds
(u_v -/+ u_omega * b/2), the vehicle's internal speed servos drive the wheels, and how much of that reaches
the body (`eq:slip`) emerges from the wheel-ground contact friction. Every control step (20 Hz):

1. the track speeds pass the optional track degradation (right track slowed by a factor on a square wave,
   downstream of and opaque to the controller, `tab:tracking_error_fault`);
2. every wheel's contact friction is set from the terrain under it: the rows of ``pair_friction`` and
   ``pair_solreffriction`` (traced leaves of mjx.Model) of that wheel's wheel-ground pairs. Explicit pairs
   take their friction from the pair in MuJoCo C and MJX alike, so no geom friction or priority can
   override the value set here; the motion resistance (damping of the two horizontal slide dofs, also a
   traced leaf) is the mean over the wheels;
3. the physics substeps run in a ``lax.scan``.

Observations: pose (x, y, yaw of the body x axis), v = (v_x^B, omega) with v_x^B the chassis velocity
projected on the body x axis and omega the body-frame yaw rate (a gyro), the features under the robot
(mean of the feature cells under the left and right track centres, as in the analytic world and
`sec:offline_training_hardware`), and the terrain id under the chassis centre.
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs import mjx_constants as C
from envs.base import Obs
from envs.mjx_import import mjx
from envs.mjx_scenes import Scene, flat_scene
from envs.terrain import cell_index, features_under_robot


@struct.dataclass
class Degradation:
    """Track degradation (`tab:tracking_error_fault`): right track speed x (1 - factor) while the fault is on.

    The fault is a square wave of ``period`` seconds, on for the first ``duty`` fraction of each period.
    """

    enabled: jnp.ndarray   # () 0.0 or 1.0
    factor: jnp.ndarray    # () fraction of the right track's commanded speed removed (0.7 in the paper)
    period: jnp.ndarray    # () [s] (3 s in the paper)
    duty: jnp.ndarray      # () fraction of each period the fault is on
    phase: jnp.ndarray = 0.0   # () [s] the square wave's clock runs ahead of the run's by this much


def no_degradation() -> Degradation:
    return Degradation(enabled=jnp.float32(0.0), factor=jnp.float32(0.7), period=jnp.float32(3.0),
                       duty=jnp.float32(0.5), phase=jnp.float32(0.0))


def paper_degradation() -> Degradation:
    """70% slower right track, step function of period 3 s (`tab:tracking_error_fault`)."""
    return no_degradation().replace(enabled=jnp.float32(1.0))


@struct.dataclass
class MjxTrackedParams:
    terrain_friction: jnp.ndarray    # (K,) Coulomb friction per terrain id
    terrain_resistance: jnp.ndarray  # (K,) [N s/m] horizontal motion resistance per terrain id
    terrain_shear: jnp.ndarray       # (K,) [s] friction-constraint time constant per terrain id (softness)
    terrain_map: jnp.ndarray         # (Hm, Wm) int32 terrain ids; rows along y, columns along x
    feature_map: jnp.ndarray         # (Hm, Wm, p) features per cell (any encoder)
    cell_size: jnp.ndarray           # () [m]
    origin: jnp.ndarray              # (2,) [m] corner of cell (0, 0)
    init_pose: jnp.ndarray           # (3,) x, y, psi at reset
    init_noise: jnp.ndarray          # (3,) std of Gaussian noise added to init_pose at reset
    degradation: Degradation
    # What varies from run to run on hardware (envs.mjx_randomization draws them per seed; defaults: none).
    friction_field: jnp.ndarray | None = None    # (Hm, Wm) factor on the terrain friction, per cell
    shear_field: jnp.ndarray | None = None       # (Hm, Wm) factor on the friction softness time constant
    resistance_field: jnp.ndarray | None = None  # (Hm, Wm) factor on the motion resistance
    pose_noise_std: jnp.ndarray = 0.0            # (3,) measured x, y, yaw: Gaussian noise std per step (jitter)
    pose_bias: jnp.ndarray = 0.0                 # (3,) constant offset of the measured x, y, yaw (drift of a run)
    vel_noise_std: jnp.ndarray = 0.0             # (2,) measured v_x^B, omega: Gaussian noise std per step
    vel_bias: jnp.ndarray = 0.0                  # (2,) constant bias of the measured v_x^B, omega
    servo_gain: jnp.ndarray = 1.0                # () factor between commanded and servo-target track speed
    cmd_noise_std: jnp.ndarray = 0.0             # (2,) Gaussian noise on (u_v, u_omega) per step
    cmd_delay: jnp.ndarray = 0.0                 # () [s] the new command reaches the servos this late (< dt)
    # (2,) [rad] the ground (every plane of the world body) turned rigidly about the world origin: by tilt[0]
    # about x (cross-slope + tilt[0]: +y rises), then by tilt[1] about -y (grade + tilt[1]: +x rises). None: as built.
    ground_tilt: jnp.ndarray | None = None
    # The ranges those draws come from (`envs.mjx_randomization.RandomizationRanges`, traced leaves the randomiser
    # reads, so runs and sweep points that differ in them share one compiled loop); None: no randomisation. The
    # world itself never reads them.
    randomization: Any = None


@struct.dataclass
class MjxTrackedState:
    data: mjx.Data
    t: jnp.ndarray           # () [s] time since reset
    track_cmd: jnp.ndarray   # (2,) left/right track speeds sent to the servos last step (after degradation)
    key: jax.Array | None = None        # per-step sensor and command noise stream
    obs_noise: jnp.ndarray | None = None  # (5,) noise of the current observation (x, y, yaw, v_x^B, omega)


def _cell(params: MjxTrackedParams, xy: jnp.ndarray):
    """(row, col) of the map cell under xy (..., 2); positions off the map read the nearest border cell."""
    return cell_index(params.terrain_map.shape[-2:], xy, params.cell_size, params.origin)


def _mat2quat(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), robust for any rotation (Shepperd's method)."""
    tr = jnp.trace(R)
    cands = jnp.stack([
        jnp.stack([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.stack([R[2, 1] - R[1, 2], 1 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]]),
        jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 + 2 * R[2, 2] - tr]),
    ])
    q = cands[jnp.argmax(jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]]))]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def _quat2mat(q: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def _quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product of (..., 4) unit quaternions (w, x, y, z): the rotation b, then a."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def ground_rotation(tilt: jnp.ndarray) -> jnp.ndarray:
    """(3, 3) rotation of `MjxTrackedParams.ground_tilt`: R_y(-tilt[1]) R_x(tilt[0])."""
    cx, sx, cy, sy = jnp.cos(tilt[0]), jnp.sin(tilt[0]), jnp.cos(-tilt[1]), jnp.sin(-tilt[1])
    one, zero = jnp.ones_like(cx), jnp.zeros_like(cx)
    rx = jnp.stack([jnp.stack([one, zero, zero]), jnp.stack([zero, cx, -sx]), jnp.stack([zero, sx, cx])])
    ry = jnp.stack([jnp.stack([cy, zero, sy]), jnp.stack([zero, one, zero]), jnp.stack([-sy, zero, cy])])
    return ry @ rx


def longitudinal_slip(v_x: jnp.ndarray, track_speed: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """kappa = -(v_x^B - Omega_tr r_tr) / v_x^B of `eq:slip`; track_speed = Omega_tr r_tr."""
    v_x = jnp.asarray(v_x)
    safe = jnp.where(jnp.abs(v_x) < eps, jnp.where(v_x < 0, -eps, eps), v_x)
    return -(v_x - track_speed) / safe


_INITIAL_SINKAGE = 1e-3   # [m] wheels start this deep in the ground, so contacts exist from the first step


class MjxTrackedWorld:
    """Tracked vehicle in MJX on one scene; stateless, everything that varies lives in MjxTrackedParams."""

    n = 2
    m = 2

    def __init__(self, scene: Scene | None = None, dt: float = 0.05):
        scene = flat_scene() if scene is None else scene
        substeps = C.control_substeps(scene.model, dt)
        self.scene, self.dt, self.substeps = scene, float(dt), substeps
        self.ids = C.resolve_ids(scene.model)
        self.feature_dim = int(scene.feature_map.shape[-1])
        self.mj_model = scene.model
        self.model = mjx.put_model(scene.model)
        self._wheel_side = jnp.asarray(np.where(self.ids.wheel_is_left, 0, 1))            # (8,) 0 left 1 right
        self._pair_wheel = jnp.asarray(self.ids.pair_wheel)
        self._planes = jnp.asarray(scene.planes, jnp.float32)
        # the ground's geoms (planes of the world body): what ground_tilt turns (MJX's kinematics place every
        # geom from the traced geom_pos / geom_quat each step, world-body geoms included)
        m = scene.model
        self._ground_geoms = np.flatnonzero((m.geom_bodyid == 0) & (m.geom_type == mujoco.mjtGeom.mjGEOM_PLANE))
        self._data0 = mjx.make_data(scene.model)
        self._wheel_offsets = jnp.asarray(scene.model.body_pos[self.ids.wheel_bodies], jnp.float32)
        self._terrain_fields = jax.jit(self._terrain_fields_from_qpos)

    # ------------------------------------------------------------------------------------- params
    def default_params(self, **overrides) -> MjxTrackedParams:
        """Scene defaults (terrain friction/resistance from `envs.mjx_scenes.TERRAINS`) with overrides, validated.

        Overriding ``terrain_map`` without ``feature_map`` rebuilds the feature map from the scene's
        per-terrain feature images, so features always follow the terrain under the robot.
        """
        s = self.scene
        if "terrain_map" in overrides and "feature_map" not in overrides:
            overrides["feature_map"] = s.feature_map_for(np.asarray(overrides["terrain_map"]))
        p = MjxTrackedParams(
            terrain_friction=jnp.asarray(s.friction), terrain_resistance=jnp.asarray(s.resistance),
            terrain_shear=jnp.asarray(s.shear),
            terrain_map=jnp.asarray(s.terrain_map, jnp.int32), feature_map=jnp.asarray(s.feature_map, jnp.float32),
            cell_size=jnp.float32(s.cell_size), origin=jnp.asarray(s.origin, jnp.float32),
            init_pose=jnp.asarray(s.start_pose, jnp.float32), init_noise=jnp.zeros(3, jnp.float32),
            degradation=no_degradation())
        p = p.replace(**{k: (v if v is None or dataclasses.is_dataclass(v) else jnp.asarray(v))
                         for k, v in overrides.items()})
        return self.validate_params(p)

    def validate_params(self, p: MjxTrackedParams) -> MjxTrackedParams:
        """Raise ValueError on bad concrete values (skipped for traced leaves); returns p."""
        def concrete(x):
            return not isinstance(x, jax.core.Tracer)

        fr, res, sh = p.terrain_friction, p.terrain_resistance, p.terrain_shear
        if not fr.shape[-1:] == res.shape[-1:] == sh.shape[-1:]:
            raise ValueError(f"terrain_friction {fr.shape}, terrain_resistance {res.shape} and terrain_shear "
                             f"{sh.shape} need one entry per terrain")
        min_tc = 2 * float(self.mj_model.opt.timestep)
        if concrete(sh) and not bool(jnp.all(jnp.isfinite(sh) & (sh >= min_tc - 1e-9))):
            raise ValueError(f"terrain shear time constants must be >= 2 physics timesteps ({min_tc} s), "
                             f"got {np.asarray(sh)}")
        if concrete(fr) and not bool(jnp.all(jnp.isfinite(fr) & (fr > 0))):
            raise ValueError(f"terrain friction must be finite and > 0, got {np.asarray(fr)}")
        if concrete(res) and not bool(jnp.all(jnp.isfinite(res) & (res >= 0))):
            raise ValueError(f"terrain resistance must be finite and >= 0, got {np.asarray(res)}")
        tm = p.terrain_map
        if not jnp.issubdtype(tm.dtype, jnp.integer):
            raise ValueError(f"terrain_map must hold integer ids, got dtype {tm.dtype}")
        if concrete(tm) and (int(tm.min()) < 0 or int(tm.max()) >= fr.shape[-1]):
            raise ValueError(f"unknown terrain id in terrain_map: ids span [{int(tm.min())}, {int(tm.max())}], "
                             f"but only {fr.shape[-1]} terrains have friction")
        if p.feature_map.shape[-3:-1] != tm.shape[-2:]:
            raise ValueError(f"feature_map {p.feature_map.shape} must be (Hm, Wm, p) for terrain_map {tm.shape}")
        if p.feature_map.shape[-1] != self.feature_dim:
            raise ValueError(f"feature_map has {p.feature_map.shape[-1]} features, world expects {self.feature_dim}")
        if concrete(p.cell_size) and not bool(jnp.all(p.cell_size > 0)):
            raise ValueError(f"cell_size must be > 0, got {p.cell_size}")
        if p.init_pose.shape[-1:] != (3,) or p.init_noise.shape[-1:] != (3,):
            raise ValueError("init_pose and init_noise must have 3 entries (x, y, psi)")
        for name in ("friction_field", "shear_field", "resistance_field"):
            f = getattr(p, name)
            if f is None:
                continue
            if f.shape[-2:] != tm.shape[-2:]:
                raise ValueError(f"{name} {f.shape} must have the terrain map's shape {tm.shape}")
            if concrete(f) and not bool(jnp.all(jnp.isfinite(f) & (f > 0))):
                raise ValueError(f"{name} must be finite and > 0 everywhere")
        pb = jnp.asarray(p.pose_bias)
        if concrete(pb) and not bool(jnp.all(jnp.isfinite(pb))):
            raise ValueError(f"pose_bias must be finite, got {np.asarray(pb)}")
        for name in ("pose_noise_std", "vel_noise_std", "cmd_noise_std"):
            x = jnp.asarray(getattr(p, name))
            if concrete(x) and not bool(jnp.all(jnp.isfinite(x) & (x >= 0))):
                raise ValueError(f"{name} must be finite and >= 0, got {np.asarray(x)}")
        if concrete(p.servo_gain) and not bool(jnp.all(jnp.asarray(p.servo_gain) > 0)):
            raise ValueError(f"servo_gain must be > 0, got {p.servo_gain}")
        cd = jnp.asarray(p.cmd_delay)
        if concrete(cd) and not bool(jnp.all((cd >= 0) & (cd < self.dt))):
            raise ValueError(f"cmd_delay must be in [0, dt = {self.dt}) s, got {np.asarray(cd)}")
        gt = p.ground_tilt
        if gt is not None and jnp.shape(gt)[-1:] != (2,):
            raise ValueError(f"ground_tilt must be (cross-slope, grade) [rad], got shape {jnp.shape(gt)}")
        if gt is not None and concrete(gt) and not bool(jnp.all(jnp.isfinite(gt) & (jnp.abs(gt) < np.radians(20)))):
            raise ValueError(f"ground_tilt must be finite and within +-20 deg, got {np.asarray(gt)}")
        if p.randomization is not None:
            p.randomization.validate()
        d = p.degradation
        if concrete(d.factor) and not bool(jnp.all((d.factor >= 0) & (d.factor <= 1))):
            raise ValueError(f"degradation factor must be in [0, 1], got {d.factor}")
        if concrete(d.period) and not bool(jnp.all(d.period > 0)):
            raise ValueError(f"degradation period must be > 0, got {d.period}")
        if concrete(d.duty) and not bool(jnp.all((d.duty > 0) & (d.duty <= 1))):
            raise ValueError(f"degradation duty must be in (0, 1], got {d.duty}")
        return p

    # ------------------------------------------------------------------------------- pieces of step
    def track_speeds(self, u: jnp.ndarray) -> jnp.ndarray:
        """(u_v, u_omega) -> commanded (left, right) track surface speeds [m/s]."""
        hw = self.ids.half_track_width
        return jnp.stack([u[0] - hw * u[1], u[0] + hw * u[1]])

    def control_times(self, n_steps: int) -> jnp.ndarray:
        """(n_steps,) the clock ``state.t`` at control steps 0..n_steps-1 after reset, accumulated in float32
        exactly as ``step`` does (k * dt computed directly lands on the other side of some fault switches)."""
        return jax.lax.scan(lambda t, _: (t + self.dt, t), jnp.zeros(()), None, length=n_steps)[1]

    @staticmethod
    def degradation_active(deg: Degradation, t: jnp.ndarray) -> jnp.ndarray:
        """1.0 while the fault is on at time t, else 0.0."""
        phase = jnp.mod(t + deg.phase, deg.period) / deg.period
        return deg.enabled * (phase < deg.duty).astype(jnp.float32)

    def degrade(self, deg: Degradation, t: jnp.ndarray, tracks: jnp.ndarray) -> jnp.ndarray:
        """Scale the right track's commanded speed by (1 - factor) while the fault is on."""
        scale = 1.0 - deg.factor * self.degradation_active(deg, t)
        return tracks * jnp.stack([jnp.ones_like(scale), scale])

    def track_commands(self, params: MjxTrackedParams, t, u) -> jnp.ndarray:
        """(2,) the servos' target track speeds for world input u at time t: the degradation, then the servo gain."""
        return self.degrade(params.degradation, t, self.track_speeds(u)) * params.servo_gain

    def wheel_positions(self, qpos: jnp.ndarray) -> jnp.ndarray:
        """(8, 3) world positions of the wheel centres (rigidly offset from the chassis) from qpos."""
        R = _quat2mat(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))
        return qpos[0:3] + self._wheel_offsets @ R.T

    def terrain_model(self, params: MjxTrackedParams, qpos: jnp.ndarray) -> mjx.Model:
        """The mjx.Model with each wheel's pair friction and friction softness, and the motion resistance,
        of the terrain under it (pair rows of a wheel get that wheel's terrain; resistance: wheel mean)."""
        r, c = _cell(params, self.wheel_positions(qpos)[:, :2])
        ids = params.terrain_map[r, c]
        mu, tc, res = params.terrain_friction[ids], params.terrain_shear[ids], params.terrain_resistance[ids]
        if params.friction_field is not None:
            mu = mu * params.friction_field[r, c]
        if params.shear_field is not None:
            tc = tc * params.shear_field[r, c]
        if params.resistance_field is not None:
            res = res * params.resistance_field[r, c]
        mu, tc = mu[self._pair_wheel], tc[self._pair_wheel]                  # (npair,)
        pf = self.model.pair_friction.at[:, 0].set(mu).at[:, 1].set(mu)
        srf = jnp.stack([tc, jnp.ones_like(tc)], axis=-1)                    # (timeconst, dampratio 1)
        damping = self.model.dof_damping.at[self.ids.slide_xy_dofs].set(res.mean())
        model = self.model.replace(pair_friction=pf, pair_solreffriction=srf, dof_damping=damping)
        if params.ground_tilt is not None:
            model = model.replace(**self.tilted_ground(params.ground_tilt))
        return model

    def tilted_ground(self, tilt: jnp.ndarray) -> dict:
        """``geom_pos`` and ``geom_quat`` of the model with the ground's planes turned by ``tilt``
        (`MjxTrackedParams.ground_tilt`) about the world origin."""
        R = ground_rotation(tilt)
        g = self._ground_geoms
        pos, quat = self.model.geom_pos, self.model.geom_quat
        q = _quat_mul(_mat2quat(R), quat[g])
        return {"geom_pos": pos.at[g].set((pos[g] @ R.T).astype(pos.dtype)),
                "geom_quat": quat.at[g].set(q.astype(quat.dtype))}

    def ground_planes(self, params: MjxTrackedParams) -> jnp.ndarray:
        """(P, 4) the ground planes n . p = d under ``params`` (turned by ``ground_tilt``: n -> R n, d kept)."""
        if params.ground_tilt is None:
            return self._planes
        R = ground_rotation(params.ground_tilt)
        return jnp.concatenate([self._planes[:, :3] @ R.T, self._planes[:, 3:]], axis=-1)

    def _terrain_fields_from_qpos(self, params: MjxTrackedParams, qpos: jnp.ndarray, t: jnp.ndarray, u: jnp.ndarray):
        m = self.terrain_model(params, qpos)
        tracks = self.track_commands(params, t, u)
        return m.pair_friction, m.pair_solreffriction, m.dof_damping, tracks[self._wheel_side]

    # ------------------------------------------------------------------------------------- World API
    def initial_qpos(self, pose: jnp.ndarray, planes: jnp.ndarray | None = None) -> jnp.ndarray:
        """qpos with the wheels resting on the ground (1 mm into it, about the static sinkage), heading pose[2];
        ``planes``: the ground (`ground_planes`; default the scene's)."""
        x, y, psi = pose[0], pose[1], pose[2]
        pl = self._planes if planes is None else planes
        heights = (pl[:, 3] - pl[:, 0] * x - pl[:, 1] * y) / pl[:, 2]
        k = jnp.argmax(heights)
        n = pl[k, :3]
        h = jnp.stack([jnp.cos(psi), jnp.sin(psi), 0.0 * psi])
        t1 = h - jnp.stack([0.0, 0.0, 1.0]) * (h @ n) / n[2]     # along n's plane, horizontal part along h
        t1 = t1 / jnp.linalg.norm(t1)
        R = jnp.stack([t1, jnp.cross(n, t1), n], axis=1)
        pos = jnp.stack([x, y, heights[k]]) + n * (self.ids.wheel_radius - _INITIAL_SINKAGE)
        qpos = jnp.zeros(self.mj_model.nq).at[0:3].set(pos).at[3:7].set(_mat2quat(R))
        return qpos

    def reset(self, params: MjxTrackedParams, key: jax.Array) -> MjxTrackedState:
        pose = params.init_pose + params.init_noise * jax.random.normal(key, (3,))
        # no mjx.forward here: everything step and observe read is a function of qpos and qvel, and
        # mjx.step computes the kinematics itself (this keeps reset cheap to compile)
        d = self._data0.replace(qpos=self.initial_qpos(pose, self.ground_planes(params)))
        return MjxTrackedState(data=d, t=jnp.zeros(()), track_cmd=jnp.zeros(2), key=jax.random.fold_in(key, 1),
                               obs_noise=jnp.zeros(5))

    def step(self, params: MjxTrackedParams, state: MjxTrackedState, u) -> MjxTrackedState:
        u = jnp.asarray(u)
        if u.shape != (2,):
            raise ValueError(f"u must have shape (2,) = (u_v, u_omega), got {u.shape}")
        k_cmd, k_obs, k_next = jax.random.split(state.key, 3)
        u = u + params.cmd_noise_std * jax.random.normal(k_cmd, (2,))
        tracks = self.track_commands(params, state.t, u)
        model = self.terrain_model(params, state.data.qpos)
        new, old = tracks[self._wheel_side], state.track_cmd[self._wheel_side]
        n_late = jnp.round(params.cmd_delay / float(self.mj_model.opt.timestep))   # substeps on the old command

        def substep(d, i):
            return mjx.step(model, d.replace(ctrl=jnp.where(i < n_late, old, new))), None

        data, _ = jax.lax.scan(substep, state.data, jnp.arange(self.substeps))
        noise = jnp.concatenate([params.pose_noise_std * jax.random.normal(k_obs, (3,)),
                                 params.vel_noise_std * jax.random.normal(jax.random.fold_in(k_obs, 1), (2,))])
        return MjxTrackedState(data=data, t=state.t + self.dt, track_cmd=tracks, key=k_next, obs_noise=noise)

    def observe(self, params: MjxTrackedParams, state: MjxTrackedState) -> Obs:
        d = state.data
        R = _quat2mat(d.qpos[3:7] / jnp.linalg.norm(d.qpos[3:7]))
        psi = jnp.arctan2(R[1, 0], R[0, 0])
        pose = jnp.stack([d.qpos[0], d.qpos[1], psi])
        v = jnp.stack([R[:, 0] @ d.qvel[0:3], d.qvel[5]])
        r, c = _cell(params, pose[:2])
        feats = features_under_robot(params.feature_map, pose, params.cell_size, params.origin,
                                     self.ids.half_track_width)   # the camera sees the ground under the true pose
        if state.obs_noise is not None:
            pose = pose + state.obs_noise[:3] + params.pose_bias
            v = v + state.obs_noise[3:] + params.vel_bias
        return Obs(pose=pose, v=v, x=v, features=feats, terrain=params.terrain_map[r, c])

    # ---------------------------------------------------------------------------------- diagnostics
    def wheel_surface_speed(self, state: MjxTrackedState) -> jnp.ndarray:
        """(2,) mean left/right wheel surface speed Omega_tr r_tr [m/s] (what `eq:slip` compares v_x with)."""
        w = state.data.qvel[self.ids.wheel_qvel] * self.ids.wheel_radius
        left = jnp.asarray(self.ids.wheel_is_left)
        return jnp.stack([jnp.sum(jnp.where(left, w, 0.0)) / left.sum(), jnp.sum(jnp.where(left, 0.0, w)) / (~left).sum()])


def native_rollout(world: MjxTrackedWorld, params: MjxTrackedParams, us: np.ndarray, key=None):
    """The same world in MuJoCo C (float64, `mujoco.mj_step`): reference for parity tests and benchmarks.

    Uses the world's own reset, command, degradation and terrain functions (evaluated eagerly), writes them
    into a copy of the MjModel every control step, and returns (poses (T+1, 3), vs (T+1, 2), qpos (T+1, nq)).
    """
    us = np.asarray(us, np.float64)
    if us.ndim != 2 or us.shape[1] != 2:
        raise ValueError(f"us must have shape (T, 2), got {us.shape}")
    key = jax.random.PRNGKey(0) if key is None else key
    m = copy.deepcopy(world.mj_model)
    if params.ground_tilt is not None:
        for name, v in world.tilted_ground(jnp.asarray(params.ground_tilt, jnp.float32)).items():
            getattr(m, name)[:] = np.asarray(v, np.float64)
    d = mujoco.MjData(m)
    st = world.reset(params, key)
    d.qpos[:] = np.asarray(st.data.qpos, np.float64)
    mujoco.mj_forward(m, d)
    poses, vs, qs = [], [], []

    def record():
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, d.qpos[3:7] / np.linalg.norm(d.qpos[3:7]))   # d.xmat lags qpos by one substep
        R = R.reshape(3, 3)
        poses.append([d.qpos[0], d.qpos[1], np.arctan2(R[1, 0], R[0, 0])])
        vs.append([R[:, 0] @ d.qvel[0:3], d.qvel[5]])
        qs.append(d.qpos.copy())

    record()
    for k, u in enumerate(us):
        pf, srf, damping, ctrl = world._terrain_fields(params, jnp.asarray(d.qpos, jnp.float32),
                                                       jnp.float32(k * world.dt), jnp.asarray(u, jnp.float32))
        m.pair_friction[:] = np.asarray(pf)
        m.pair_solreffriction[:] = np.asarray(srf)
        m.dof_damping[:] = np.asarray(damping)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(world.substeps):
            mujoco.mj_step(m, d)
        record()
    return np.array(poses), np.array(vs), np.array(qs)
