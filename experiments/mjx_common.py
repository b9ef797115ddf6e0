"""What the MJX tracked-vehicle experiments share (`experiments.mjx_slopes`, `experiments.mjx_degradation`):
the identified nominal model, the random-waypoint driver that logs training data, input limits, the position
gains, the per-seed randomisation, the trained slopes basis, and the MJX-specific diagnostics."""
from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import mjx_randomization as R
from envs.mjx_randomization import MjxRandomization
from envs.mjx_scenes import slopes_scene
from envs.mjx_tracked import MjxTrackedWorld, no_degradation
from experiments import gains as paper_gains
from experiments import harness
from experiments.config import Config
from magic_jax import dataset
from magic_jax.laws import tracked_velocity_law
from magic_jax.reference import PositionGains
from magic_jax.rollout import RANDOMIZE_STREAM
from magic_jax.vehicle import nominal_matrices, wrap_angle


def nominal_model(sysid_dir: str):
    """(A_n, B_n, VehicleParams) identified on flat concrete (runs sysid if its result is missing)."""
    from experiments.sysid_mjx import load_or_identify

    vp = load_or_identify(sysid_dir)
    A, B = nominal_matrices(vp)
    return A, B, vp


TRAIN_DT = 0.05   # [s] the control period of the training drives (and the paper's 20 Hz)


def slopes_world(scene_cfg: dict, dt: float = TRAIN_DT):
    """The slopes scene's MJX world at control period ``dt`` and its default params."""
    scene = slopes_scene(cross_slope_deg=scene_cfg["cross_slope_deg"], grades_deg=tuple(scene_cfg["grades_deg"]),
                         lengths=tuple(scene_cfg["lengths"]), terrain_names=tuple(scene_cfg["terrain_names"]),
                         images=scene_cfg["images"])
    world = MjxTrackedWorld(scene, dt=float(dt))
    return world, world.default_params()


def oracle_world(world):
    """The same MJX world with each cell's features replaced by the one-hot of its terrain id (the features enter
    only the controller, so its runs pair with ``world``'s seed by seed); returns (world, default params)."""
    ow = MjxTrackedWorld(world.scene.one_hot(), dt=world.dt)
    return ow, ow.default_params()


def fitted_oracle_basis(config: dict, world, A, B, print_fn=print):
    """The ceiling's basis (`magic_jax.basis.feature_linear_from_matrices`) from logged runs: the training drives of
    ``config.data`` repeated on the one-hot ``oracle_world`` (same keys, so the same drives), then one control-matrix
    error per terrain fitted by least squares (`magic_jax.basis.fit_feature_control_matrices`). The log is kept
    beside the training log (``*_oracle.npz``). Returns (oracle world, its params, basis, fitted dB per terrain)."""
    from magic_jax.basis import feature_linear_from_matrices, fit_feature_control_matrices

    ow, oparams = oracle_world(world)
    # the drives repeat the training log's, so they run at its control period whatever the evaluation's
    drive_world = ow if abs(ow.dt - TRAIN_DT) < 1e-12 else MjxTrackedWorld(ow.scene, dt=TRAIN_DT)
    d = config["data"]
    path = os.path.splitext(d["path"])[0] + "_oracle.npz"
    want = json.loads(json.dumps(d.to_dict() if hasattr(d, "to_dict") else dict(d)))
    log = None
    if os.path.exists(path):
        log, meta = dataset.load_log(path)
        if meta.get("data_config") != want:
            log = None
    if log is None:
        t0 = time.time()
        orand, oranges = randomization(config["eval"]["friction_jitter"], without_camera(d["randomization"]))
        log = waypoint_drives(drive_world, drive_world.default_params().replace(randomization=oranges), A, B, d,
                              randomize=orand)
        dataset.save_log(path, log, {"kind": "oracle drives (one-hot terrain features)", "data_config": want,
                                     "command": "python -m experiments.mjx_slopes (oracle collector)"})
        print_fn(f"logged the oracle drives in {time.time() - t0:.1f} s -> {path}")
    valid = log.valid_steps()
    C = fit_feature_control_matrices(np.asarray(log.E)[valid], np.asarray(log.u)[valid], np.asarray(log.y)[valid])
    return ow, oparams, feature_linear_from_matrices(C), C


def input_limits(u_limits):
    """(u_min, u_max), shape (2,) each, from ``None`` (no controller-side clip) or ``[u_min, u_max]``, where each
    bound is a number (both inputs) or ``[u_v, u_omega]``."""
    if u_limits is None:
        return jnp.full(2, -jnp.inf, jnp.float32), jnp.full(2, jnp.inf, jnp.float32)
    msg = (f"u_limits must be None or [u_min, u_max], each a number or [u_v, u_omega], with min < max, "
           f"got {u_limits!r}")
    try:
        lo, hi = (np.broadcast_to(np.asarray(x, np.float64), (2,)) for x in u_limits)
    except (TypeError, ValueError):
        raise ValueError(msg) from None
    if np.isnan(lo).any() or np.isnan(hi).any() or not (lo < hi).all():
        raise ValueError(msg)
    return jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)


def position_gains(gains: dict) -> PositionGains:
    """The position reference's gains (`eq:v_I_error`, `eq:kinematic_angle`) of a gain table."""
    return PositionGains(k_p=jnp.asarray(gains["k_p"], jnp.float32), k_psi=jnp.float32(gains["k_psi"]))


def controllers(config: dict, A, B, dt, which, basis=None, info=None, u_limits="config", stats=None,
                oracle_basis=None) -> dict:
    """`experiments.gains.tracked_controllers` with the config's gains, adaptation and input limits; ``stats``
    (`experiments.harness.BasisStatistics`) for the never-worse rows, ``oracle_basis`` for the ceiling."""
    lo, hi = input_limits(config["u_limits"] if u_limits == "config" else u_limits)
    return paper_gains.tracked_controllers(config["gains"], A, B, dt, config["adaptation"], which, basis, info,
                                           u_min=lo, u_max=hi, stats=stats, oracle_basis=oracle_basis,
                                           rho=config.get("projection_rho", paper_gains.PROJECTION_RHO))


def basis_statistics(config: dict, basis, info, B):
    """`experiments.harness.BasisStatistics` of a slopes-trained basis on its training log (``config.data.path``)."""
    return harness.basis_statistics(basis, harness.training_log(info, config["data"]["path"]), B)


@dataclasses.dataclass(frozen=True)
class FrictionJitter:
    """Per-seed randomisation: every terrain's Coulomb friction x U[1 - j, 1 + j] ("raked between runs").

    A pure function of the key (`magic_jax.rollout.monte_carlo` vmaps it with the closed loop); frozen and
    hashable, so the compiled closed loop is reused across calls with the same jitter.
    """

    jitter: tuple   # one j per terrain, or one for all

    def __call__(self, params, key):
        j = jnp.asarray(self.jitter, jnp.float32)
        scale = 1.0 + j * jax.random.uniform(key, j.shape, minval=-1.0, maxval=1.0)
        return params.replace(terrain_friction=params.terrain_friction * scale)


@dataclasses.dataclass(frozen=True)
class RandomizationConfig(Config):
    """Per-seed ranges of `envs.mjx_randomization.RandomizationRanges` (the module's docstring gives each range's
    source) and the randomiser's ``field_cells`` and ``fault_phase``; ``off()`` sets every range to zero. The
    per-terrain friction jitter stays in each experiment's own config. `randomization` makes both."""

    enabled: bool = True               # False: every range below counts as zero (the earlier, unrandomised runs)
    # defaults: the documented ranges of envs.mjx_randomization.DEFAULT (one source); no fault ranges
    friction_field_std: float = R.DEFAULT["friction_field_std"]
    shear_field_std: float = R.DEFAULT["shear_field_std"]
    resistance_field_std: float = R.DEFAULT["resistance_field_std"]
    field_cells: float = R.DEFAULT["field_cells"]
    pose_noise_std: tuple = R.DEFAULT["pose_noise_std"]      # per-step jitter [m, m, rad]
    pose_bias_max: tuple = R.DEFAULT["pose_bias_max"]        # per-run drift [m, m, rad]
    vel_noise_std: tuple = R.DEFAULT["vel_noise_std"]
    vel_bias_max: tuple = R.DEFAULT["vel_bias_max"]
    servo_gain_range: float = R.DEFAULT["servo_gain_range"]
    cmd_delay_max: float = R.DEFAULT["cmd_delay_max"]
    cmd_noise_std: tuple = R.DEFAULT["cmd_noise_std"]
    fault_factor_range: float = 0.0
    fault_period_range: float = 0.0
    fault_phase: bool = False
    # where the eval configs turn them on (EVAL_RANDOMIZATION, FAULT_RANDOMIZATION): the documented ranges of
    # envs.mjx_randomization.REFERENCE, SLOPE, CAMERA; zero here, so the training drives' config (and log) stay
    # as they were (a config without them means them off)
    ref_delay_max: float = 0.0           # [s]
    ref_time_scale_range: float = 0.0
    slope_tilt_max: tuple = (0.0, 0.0)   # [rad] (cross-slope, grade); envs.mjx_randomization.SLOPE
    exposure_gain_range: float = 0.0     # the camera image before the encoder: envs.mjx_randomization.CAMERA
    exposure_offset_max: float = 0.0
    blur_sigma_max: float = 0.0          # [px]

    def off(self) -> "RandomizationConfig":
        zero = {f.name: (tuple(0.0 for _ in getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else (False if f.name == "fault_phase" else 0.0))
                for f in dataclasses.fields(self) if f.name not in ("field_cells", "enabled")}
        return self.replace(**zero)


EVAL_RANDOMIZATION = RandomizationConfig(**R.REFERENCE, **R.SLOPE, **R.CAMERA)    # the slopes' evaluation
# the slopes' training drives: the evaluation's ranges (a driver has no reference, so no timing); a basis trained
# without the camera and tilt ranges loses control in 18 of 40 faulted runs (docs/mjx.md)
TRAIN_RANDOMIZATION = RandomizationConfig(**R.SLOPE, **R.CAMERA)
FAULT_RANDOMIZATION = RandomizationConfig(**R.REFERENCE, **R.CAMERA, **R.FAULT)    # the degradation's (level floor)


def randomization(friction_jitter, cfg, world=None) -> tuple[MjxRandomization, R.RandomizationRanges]:
    """The per-seed randomisation of an experiment, (randomiser, ranges) of
    `envs.mjx_randomization.MjxRandomization.of`: its per-terrain friction jitter and the ranges of ``cfg``, every
    nonzero one drawn. The ranges go into the world's params (``params.replace(randomization=ranges)``), where the
    randomiser reads them. ``world``: the MJX world whose scene's images and encoder the camera ranges re-run
    (needed only for those)."""
    cfg = RandomizationConfig.coerce(cfg)
    if not cfg.enabled:
        cfg = cfg.off()
    kw = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "enabled"}
    kw = {k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v for k, v in kw.items()}
    if world is not None and any(kw[n] for n in R.CAMERA_RANGES):
        kw["camera"] = R.TerrainCamera.of_scene(world.scene)
    return MjxRandomization.of(friction_jitter=tuple(float(j) for j in friction_jitter), **kw)


def randomization_text_added(r: dict) -> str:
    """The report's words for the slope angle, camera and reference-timing ranges of a RandomizationConfig dict
    (empty where they are zero or absent)."""
    out = []
    tilt = [float(x) for x in r.get("slope_tilt_max", (0.0, 0.0))]
    if any(tilt):
        out.append(f"slope angle +-{np.degrees(tilt[0]):.1f} deg across, +-{np.degrees(tilt[1]):.1f} deg along")
    if r.get("exposure_gain_range") or r.get("exposure_offset_max") or r.get("blur_sigma_max"):
        out.append(f"camera exposure gain +-{r.get('exposure_gain_range', 0):g}, offset +-"
                   f"{r.get('exposure_offset_max', 0):g}, blur sigma up to {r.get('blur_sigma_max', 0):g} px")
    if r.get("ref_delay_max") or r.get("ref_time_scale_range"):
        out.append(f"reference start delay up to {r.get('ref_delay_max', 0):g} s and time scale "
                   f"+-{r.get('ref_time_scale_range', 0):g}")
    return "".join(", " + x for x in out)


bootstrap_reduction = harness.bootstrap_reduction  # (moved to experiments.harness; kept for its callers here)


def without_camera(cfg) -> "RandomizationConfig":
    """``cfg`` with the camera ranges zero: for the ceiling's one-hot worlds, whose features are the truth rather
    than an encoder's. The other draws are unchanged (the camera's come from their own key stream)."""
    return RandomizationConfig.coerce(cfg).replace(exposure_gain_range=0.0, exposure_offset_max=0.0,
                                                   blur_sigma_max=0.0)


def spread_figure(trajs: dict, dt: float, path: str, title: str, colours: dict | None = None) -> None:
    """Per-seed spread: every run's position error over time (thin lines) per controller, and the distribution of
    per-seed position RMSE (box and points)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = colours or {"pd": "tab:gray", "constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2.2, 1]})
    names = list(trajs)
    rmse = []
    for name in names:
        tr = trajs[name]
        err = np.linalg.norm(np.asarray(tr.pose)[..., :2] - np.asarray(tr.p_d), axis=-1)
        t = np.arange(err.shape[1]) * dt
        for e in err:
            ax0.plot(t, e, color=colours.get(name), lw=0.4, alpha=0.35)
        ax0.plot([], [], color=colours.get(name), label=name.replace("_", " "))
        rmse.append(np.sqrt((err ** 2).mean(1)))
    ax0.set_xlabel("t [s]")
    ax0.set_ylabel("position error [m] (each run)")
    ax0.legend(fontsize=8)
    ax0.grid(alpha=0.3)
    ax1.boxplot(rmse, showfliers=False)
    ax1.set_xticks(range(1, len(names) + 1), [n.replace("_", " ") for n in names])
    rng = np.random.default_rng(0)
    for i, r in enumerate(rmse, start=1):
        ax1.plot(i + 0.08 * rng.standard_normal(r.size), r, ".", color=colours.get(names[i - 1]), ms=4)
    ax1.set_ylabel("position RMSE per run [m]")
    ax1.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    harness.save_figure(fig, path)


# ------------------------------------------------------------------------------------------ data log

@struct.dataclass
class WaypointDriver:
    """Heads for a random waypoint in ``region`` at a random speed (turning on the spot when it is behind), picks a
    new one when within 0.5 m, and adds a held random perturbation to both inputs (new value every
    ``perturb_hold``) so the log excites the dynamics beyond the driver's habits."""

    key: jax.Array
    lo: jnp.ndarray          # (2,) x_min, y_min
    hi: jnp.ndarray          # (2,) x_max, y_max
    speed_range: jnp.ndarray  # (2,)
    perturb_std: jnp.ndarray  # (2,)
    u_max: jnp.ndarray       # (2,)
    first_waypoint: jnp.ndarray  # (2,)
    hold_min: int = struct.field(pytree_node=False, default=10)
    hold_max: int = struct.field(pytree_node=False, default=40)

    def init(self, obs):
        return (self.first_waypoint, jnp.float32(0.3), jnp.zeros(2), jnp.int32(0))

    def act(self, state, obs, k):
        wp, speed, pert, hold = state
        kk = jax.random.split(jax.random.fold_in(self.key, k), 4)
        d = wp - obs.pose[:2]
        reached = jnp.linalg.norm(d) < 0.5
        wp = jnp.where(reached, jax.random.uniform(kk[0], (2,), minval=self.lo, maxval=self.hi), wp)
        speed = jnp.where(reached, jax.random.uniform(kk[1], (), minval=self.speed_range[0],
                                                      maxval=self.speed_range[1]), speed)
        new_pert = hold <= 0
        pert = jnp.where(new_pert, self.perturb_std * jax.random.normal(kk[2], (2,)), pert)
        hold = jnp.where(new_pert, jax.random.randint(kk[3], (), self.hold_min, self.hold_max + 1), hold - 1)
        d = wp - obs.pose[:2]
        err = wrap_angle(jnp.arctan2(d[1], d[0]) - obs.pose[2])
        u = jnp.stack([speed * jnp.maximum(jnp.cos(err), 0.0), 1.5 * err]) + pert
        return jnp.clip(u, -self.u_max, self.u_max), (wp, speed, pert, hold)


def waypoint_drives(world: MjxTrackedWorld, params, A, B, cfg: dict, randomize=None) -> dataset.DrivingLog:
    """``num_drives`` drives of ``drive_s`` seconds by a `WaypointDriver` from random start poses; a DrivingLog
    with residuals of the nominal model (A_n, B_n), through `magic_jax.dataset.drive`. ``randomize(params, key)``
    redraws each drive's world (the evaluation's randomisation, its ranges in ``params.randomization``; its key
    comes from the drive's key, and the drive keys from ``cfg["seed"]``, so they are not the keys of evaluation
    seeds)."""
    dt = world.dt
    n_steps = int(round(cfg["drive_s"] / dt))
    x0, x1, y0, y1 = cfg["region"]
    lo, hi = jnp.array([x0, y0]), jnp.array([x1, y1])
    h_lo, h_hi = (max(1, int(round(h / dt))) for h in cfg["perturb_hold_s"])
    model = tracked_velocity_law(A, B, 1.0)

    def one(key):
        k_start, k_psi, k_wp, k_reset, k_run = jax.random.split(key, 5)
        start = jax.random.uniform(k_start, (2,), minval=lo, maxval=hi)
        psi0 = jax.random.uniform(k_psi, (), minval=-jnp.pi, maxval=jnp.pi)
        p = params.replace(init_pose=jnp.concatenate([start, psi0[None]]))
        if randomize is not None:
            p = randomize(p, jax.random.fold_in(key, RANDOMIZE_STREAM))
        driver = WaypointDriver(key=k_run, lo=lo, hi=hi, speed_range=jnp.asarray(cfg["speed_range"], jnp.float32),
                                perturb_std=jnp.asarray(cfg["perturb_std"], jnp.float32),
                                u_max=jnp.asarray(cfg["u_max"], jnp.float32),
                                first_waypoint=jax.random.uniform(k_wp, (2,), minval=lo, maxval=hi),
                                hold_min=h_lo, hold_max=h_hi)
        return dataset.drive(world, p, driver, k_reset, n_steps, model)

    keys = jax.random.split(jax.random.key(cfg["seed"]), cfg["num_drives"])
    drives = jax.jit(jax.vmap(one))(keys)
    return dataset.log_from_drives(drives, dt, cfg["lpf_tau"], constant=(A, B))


def same_data_config(logged: dict, now: dict) -> bool:
    """Whether a log whose how-sidecar says ``logged`` was made under the data config ``now``. A log from before
    the drives were randomised matches a config with the randomisation off; a randomisation range added since
    (absent from ``logged``) matches where ``now`` has it off."""
    now = json.loads(json.dumps(now))
    if "randomization" not in logged:          # logged before drives were randomised
        logged = dict(logged, randomization=None)
        now = dict(now, randomization=None if not now["randomization"]["enabled"] else now["randomization"])
    if isinstance(logged.get("randomization"), dict) and now["randomization"]:
        off = json.loads(json.dumps(RandomizationConfig().off().to_dict()))
        logged = dict(logged, randomization={**{k: v for k, v in now["randomization"].items()
                                                if k not in logged["randomization"] and v == off.get(k)},
                                             **logged["randomization"]})
    return logged == now


def slopes_basis(config: dict, print_fn=print):
    """The DNN Phi trained on the slopes log (`experiments.mjx_slopes` config), logging and training it first
    if the checkpoint is missing; returns (basis, info)."""
    world, params = slopes_world(config["scene"])
    A, B, _ = nominal_model(config["sysid_dir"])

    def make_log(path):
        t0 = time.time()
        d = config["data"]
        randomize, ranges = randomization(config["eval"]["friction_jitter"], d["randomization"], world)
        log = waypoint_drives(world, params.replace(randomization=ranges), A, B, d, randomize=randomize)
        how = {"kind": "mjx_slopes waypoint drives", "data_config": config["data"].to_dict(),
               "scene": config["scene"].to_dict(),
               "A": np.asarray(A).tolist(), "B": np.asarray(B).tolist(),
               "command": "python -m experiments.mjx_slopes (collector)"}
        dataset.save_log(path, log, how)
        print_fn(f"logged {config['data']['num_drives']} x {config['data']['drive_s']:.0f} s on the slopes in "
                 f"{time.time() - t0:.1f} s -> {path}")

    from experiments.train import TrainRunConfig

    path = config["data"]["path"]
    if os.path.exists(path):
        # a log made under another data config (e.g. other randomisation ranges) must not train this basis
        logged = (dataset.load_log(path)[1].get("made_by") or {}).get("data_config")   # save_log's how-sidecar
        if logged is not None and not same_data_config(logged, config["data"].to_dict()):
            raise ValueError(f"{path} was logged with another data config than this run's; delete it and "
                             f"{config['checkpoint']} (trained on it), or point data.path and checkpoint elsewhere")
    tcfg = TrainRunConfig(data=path, results=config["train_results"], train=config["train"])
    return harness.ensure_basis(config["checkpoint"], tcfg, make_log=make_log, world=world,
                                law=tracked_velocity_law(A, B, 1.0), print_fn=print_fn)


# --------------------------------------------------------------------------------------- diagnostics

def applied_track_commands(world, u, degradation=None):
    """(..., T, 2) left/right track speeds the servos are sent for logged (..., T, 2) inputs u, after the fault.

    The world's own ``track_speeds`` and ``degrade`` on its own clock (``control_times``), as in
    `MjxTrackedWorld.step`; this is what the actuators' ctrlrange clamps. ``degradation`` is one unbatched
    `envs.mjx_tracked.Degradation` (None: no fault).
    """
    u = jnp.asarray(u, jnp.float32)
    deg = no_degradation() if degradation is None else degradation
    per_step = jax.vmap(lambda t, u_t: world.degrade(deg, t, world.track_speeds(u_t)))
    runs = u.reshape((-1,) + u.shape[-2:])
    tracks = jax.vmap(per_step, in_axes=(None, 0))(world.control_times(u.shape[-2]), runs)
    return np.asarray(tracks).reshape(u.shape)


def mjx_statistics(traj, dt, B=None, world=None, degradation=None, box=None) -> dict:
    """`experiments.harness.controller_statistics`, plus what explains a failure.

    ``max_abs_u``: the largest |u_v|, |u_omega| commanded. ``phi_singular_values_median``: singular values of Phi
    as an (n m, n_theta) matrix, median over runs and steps (how far a unit of theta moves B_hat; all 1 for
    `eq:constant_phi`). With ``B`` (the nominal B_n): ``min_sigma_B_hat``, the smallest singular value of
    B_n + Phi theta_hat reached in each run (statistics over runs). With ``world``: ``track_limit_steps``, steps
    where a track speed sent to the servos (after the ``degradation``, if any) exceeded the actuators'
    ctrlrange, which MuJoCo clamps. With ``box`` (a ``u_limits`` value): ``steps_outside_box``, steps whose u
    lies outside that box.
    """
    from magic_jax.metrics import seed_statistics
    from magic_jax.rollout import trajectory_metrics

    m = trajectory_metrics(traj, dt)
    out = harness.controller_statistics(traj, dt, m)
    out["position_rmse_per_run"] = [float(x) for x in np.asarray(m["position_rmse"])]
    u = np.asarray(traj.u)
    out["max_abs_u"] = [float(x) for x in np.abs(u).reshape(-1, u.shape[-1]).max(axis=0)]
    phi = np.asarray(traj.phi)
    s_phi = np.linalg.svd(phi.reshape(phi.shape[:-3] + (-1, phi.shape[-1])), compute_uv=False)
    out["phi_singular_values_median"] = [float(x) for x in np.median(s_phi.reshape(-1, s_phi.shape[-1]), axis=0)]
    if B is not None:
        sig = np.linalg.svd(np.asarray(B)[None, None] + np.asarray(traj.phi_theta), compute_uv=False)
        out["min_sigma_B_hat"] = seed_statistics(sig[..., -1].min(axis=1))
    if world is not None:
        tracks = applied_track_commands(world, u, degradation)
        limit = float(np.abs(world.mj_model.actuator_ctrlrange).min())
        out["track_limit_steps"] = int((np.abs(tracks) > limit + 1e-6).any(axis=-1).sum())
        out["track_speed_limit"] = limit
    if box is not None:
        lo, hi = (np.asarray(x) for x in input_limits(box))
        out["steps_outside_box"] = int(((u < lo - 1e-6) | (u > hi + 1e-6)).any(axis=-1).sum())
    return out


def seed_params(base, init_pose, init_noise):
    """The base params with the evaluation's start pose and its per-seed noise (drawn by ``reset`` from the key)."""
    return base.replace(init_pose=jnp.asarray(init_pose, jnp.float32), init_noise=jnp.asarray(init_noise, jnp.float32))
