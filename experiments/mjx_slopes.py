"""The slopes experiment of `sec:experiments_mars_slopes_JPL` in MuJoCo/MJX: constant Phi vs DNN Phi.

Scenario (``default_config``): the slopes scene of `envs.mjx_scenes` (grippy flagstone then slipping
gravel, each 6 m long along x, both tilted 12 deg across the path, the gravel one also climbing 5 deg).

1. Nominal model: A_n, B_n from system identification on flat concrete (`experiments.sysid_mjx`).
2. Training data: 20 minutes of random driving logged on the slopes (4 drives of 5 min, like the paper's
   tele-operation: a random-waypoint driver over both slopes with random speeds and held input
   perturbations, so the log has single-slope segments and transitions); residuals as on hardware.
3. Phi: the DNN of `fig:dnn_architecture` trained with Algorithm 1 (`tab:hyperparameters`), reusing
   `make train`'s pipeline (checkpoint in ``checkpoints/mjx_slopes``).
4. Evaluation: a straight line across both slopes (x = -1 m to 12.5 m at 0.4 m/s, y = 0), 40 runs per
   controller, gains of `tab:control_coeffs_slopes`; runs differ by start pose noise and by the surfaces'
   friction (+-5 % flagstone, +-10 % gravel, "raked between runs"). Position RMSE as in
   `tab:tracking_error_mars_yard`; tracking error over time like `fig:tracking_error_plot`.

    python -m experiments.mjx_slopes [--seeds 40 | --seed-list 3,5] [--out results/mjx_slopes]
"""
from __future__ import annotations

import argparse
import copy
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.mjx_scenes import TERRAINS, slopes_scene
from envs.mjx_tracked import MjxTrackedWorld, no_degradation
from experiments.cli import add_seed_args, seeds_from_args
from magic_jax import dataset
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.metrics import seed_statistics
from magic_jax.reference import PositionGains, PositionReference, line_trajectory
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.residual import residuals_from_log
from magic_jax.rollout import check_finite, rollout, trajectory_metrics, validate_rollout_inputs
from magic_jax.vehicle import nominal_matrices, wrap_angle

PAPER_RMSE = {"constant_phi": (0.130, 0.038), "dnn_phi": (0.061, 0.022)}   # tab:tracking_error_mars_yard
PAPER_IMPROVEMENT_PCT = 53.0

# tab:control_coeffs_slopes (both controllers)
SLOPES_GAINS = {"k_px": 0.8, "k_py": 0.8, "k_dx": 0.5, "k_domega": 1.6, "k_psi": 2.3, "gamma0": 0.2, "Q": 0.1,
                "R": 5.0, "lam": 0.01}


def default_config() -> dict:
    from magic_jax.meta_learning import TrainConfig

    return {
        "scene": {"cross_slope_deg": 12.0, "grades_deg": [0.0, 5.0], "lengths": [6.0, 6.0],
                  "terrain_names": ["flagstone", "gravel"]},
        "sysid_dir": "results/sysid",
        "data": {"path": "data/mjx_slopes/slopes_drive.npz", "num_drives": 4, "drive_s": 300.0, "seed": 0,
                 "region": [0.5, 11.5, -2.5, 2.5], "speed_range": [0.1, 0.6], "perturb_std": [0.1, 0.3],
                 "perturb_hold_s": [0.5, 2.0], "u_max": [1.0, 2.0], "lpf_tau": 0.0},
        "checkpoint": "checkpoints/mjx_slopes",
        "train_results": "results/mjx_slopes/train",
        "train": TrainConfig(steps=2000).to_dict(),   # tab:hyperparameters; steps: ours (CPU budget)
        "eval": {"start": [-1.0, 0.0], "end_x": 12.5, "speed": 0.4, "init_noise": [0.05, 0.05, 0.03],
                 "friction_jitter": [0.05, 0.10]},
        "gains": dict(SLOPES_GAINS),
        # No controller-side clip of (u_v, u_omega): the paper gives none, and the vehicle limits itself (the
        # MJCF's track-speed ctrlrange and torque forcerange, like the GVR-Bot's internal speed controller).
        # A box here, e.g. [[-1, -3], [1, 3]], is a user choice; `experiments.mjx_degradation` reports it too.
        "u_limits": None,
        "adaptation": {"law": "diagonal", "gamma_sign": -1, "discretisation": "exact"},
    }


# ----------------------------------------------------------------------------------------------- world

def build_world(config: dict):
    s = config["scene"]
    scene = slopes_scene(cross_slope_deg=s["cross_slope_deg"], grades_deg=tuple(s["grades_deg"]),
                         lengths=tuple(s["lengths"]), terrain_names=tuple(s["terrain_names"]))
    world = MjxTrackedWorld(scene)
    return world, world.default_params()


def nominal_model(config: dict):
    """(A_n, B_n, VehicleParams) identified on flat concrete (runs sysid if its result is missing)."""
    from experiments.sysid_mjx import load_or_identify

    vp = load_or_identify(config["sysid_dir"])
    A, B = nominal_matrices(vp)
    return A, B, vp


# ------------------------------------------------------------------------------------------ data log

def waypoint_drives(world: MjxTrackedWorld, params, A, B, cfg: dict):
    """``num_drives`` drives of ``drive_s`` seconds by a random-waypoint driver; returns a DrivingLog.

    The driver heads for a random waypoint in ``region`` at a random speed (turning on the spot when the
    waypoint is behind), picks a new one when within 0.5 m, and adds a held random perturbation to both
    inputs (new value every ``perturb_hold_s``) so the log excites the dynamics beyond the driver's habits.
    """
    dt = world.dt
    n_steps = int(round(cfg["drive_s"] / dt))
    x0, x1, y0, y1 = cfg["region"]
    lo, hi = jnp.array([x0, y0]), jnp.array([x1, y1])
    v_lo, v_hi = cfg["speed_range"]
    h_lo, h_hi = (max(1, int(round(h / dt))) for h in cfg["perturb_hold_s"])
    u_max = jnp.asarray(cfg["u_max"], jnp.float32)
    std = jnp.asarray(cfg["perturb_std"], jnp.float32)

    def drive(key):
        k_start, k_run = jax.random.split(key)
        ks = jax.random.split(k_start, 3)
        start = jax.random.uniform(ks[0], (2,), minval=lo, maxval=hi)
        psi0 = jax.random.uniform(ks[1], (), minval=-jnp.pi, maxval=jnp.pi)
        p = params.replace(init_pose=jnp.concatenate([start, psi0[None]]))
        state = world.reset(p, ks[2])
        carry0 = (state, jax.random.uniform(ks[0], (2,), minval=lo, maxval=hi), jnp.float32(0.3),
                  jnp.zeros(2), jnp.int32(0))

        def step(carry, k):
            state, wp, speed, pert, hold = carry
            kk = jax.random.split(jax.random.fold_in(k_run, k), 4)
            obs = world.observe(p, state)
            d = wp - obs.pose[:2]
            reached = jnp.linalg.norm(d) < 0.5
            wp = jnp.where(reached, jax.random.uniform(kk[0], (2,), minval=lo, maxval=hi), wp)
            speed = jnp.where(reached, jax.random.uniform(kk[1], (), minval=v_lo, maxval=v_hi), speed)
            new_pert = hold <= 0
            pert = jnp.where(new_pert, std * jax.random.normal(kk[2], (2,)), pert)
            hold = jnp.where(new_pert, jax.random.randint(kk[3], (), h_lo, h_hi + 1), hold - 1)
            d = wp - obs.pose[:2]
            err = wrap_angle(jnp.arctan2(d[1], d[0]) - obs.pose[2])
            u = jnp.stack([speed * jnp.maximum(jnp.cos(err), 0.0), 1.5 * err]) + pert
            u = jnp.clip(u, -u_max, u_max)
            state = world.step(p, state, u)
            return (state, wp, speed, pert, hold), (obs.v, u, obs.features)

        (state, *_), (v, u, E) = jax.lax.scan(step, carry0, jnp.arange(n_steps))
        v = jnp.concatenate([v, world.observe(p, state).v[None]])
        alpha = 1.0 if cfg["lpf_tau"] == 0 else dt / (dt + cfg["lpf_tau"])
        u_ext = jnp.concatenate([u, u[-1:]])
        y = residuals_from_log(v, u_ext, A, B, dt, alpha)
        return v[:-1], u, E, y

    keys = jax.random.split(jax.random.key(cfg["seed"]), cfg["num_drives"])
    x, u, E, y = jax.jit(jax.vmap(drive))(keys)
    log = dataset.DrivingLog(x=np.asarray(x), u=np.asarray(u), E=np.asarray(E), y=np.asarray(y),
                             lengths=np.full(cfg["num_drives"], n_steps, np.int32), dt=dt)
    dataset.validate_log(log)
    return log


def ensure_basis(config: dict, world, params, A, B, print_fn=print):
    """Train Phi on the slopes log (collecting it first if missing) unless a checkpoint exists."""
    from experiments import train as train_exp
    from magic_jax.checkpoint import load_basis

    ckpt = config["checkpoint"]
    if not os.path.exists(os.path.join(ckpt, "sidecar.json")):
        path = config["data"]["path"]
        if not os.path.exists(path):
            t0 = time.time()
            log = waypoint_drives(world, params, A, B, config["data"])
            how = {"kind": "mjx_slopes waypoint drives", "data_config": config["data"], "scene": config["scene"],
                   "A": np.asarray(A).tolist(), "B": np.asarray(B).tolist(),
                   "command": "python -m experiments.mjx_slopes (collector)"}
            dataset.save_log(path, log, how)
            print_fn(f"logged {config['data']['num_drives']} x {config['data']['drive_s']:.0f} s on the slopes in "
                     f"{time.time() - t0:.1f} s -> {path}")
        tcfg = {"data": path, "out": ckpt, "results": config["train_results"], "train": config["train"]}
        train_exp.run(tcfg, print_fn=print_fn)
    return load_basis(ckpt, world=world)


# --------------------------------------------------------------------------------------- controllers

def make_controllers(config: dict, A, B, dt, basis=None, info=None) -> dict:
    """PD, constant Phi and (if a basis is given) DNN Phi, all with `tab:control_coeffs_slopes`."""
    g, a = config["gains"], config["adaptation"]
    lo, hi = input_limits(config["u_limits"])
    common = dict(A=A, B=B, dt=dt, k_d=[g["k_dx"], g["k_domega"]], gamma0=g["gamma0"], Q=g["Q"], R=g["R"],
                  lam=g["lam"], law=a["law"], gamma_sign=a["gamma_sign"], discretisation=a["discretisation"],
                  u_min=lo, u_max=hi)
    out = {"pd": make_controller(basis=constant_phi(), adapt=False, **common),
           "constant_phi": make_controller(basis=constant_phi(), **common)}
    if basis is not None:
        out["dnn_phi"] = make_controller(basis=basis, theta0=jnp.asarray(info["theta_converged"], jnp.float32),
                                         **common)
    return out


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


def position_gains(config: dict) -> PositionGains:
    g = config["gains"]
    return PositionGains(k_p=jnp.array([g["k_px"], g["k_py"]], jnp.float32), k_psi=jnp.float32(g["k_psi"]))


def seed_world_params(world, base, seeds, init_pose, init_noise, jitter):
    """One params per seed: start pose noise (via the reset key) and per-terrain friction x U[1 - j, 1 + j]."""
    if len(seeds) == 0:
        raise ValueError("seeds must hold at least one seed")
    jitter = jnp.asarray(jitter, jnp.float32)
    out = []
    for s in seeds:
        k = jax.random.fold_in(jax.random.key(12345), int(s))
        scale = 1.0 + jitter * jax.random.uniform(k, jitter.shape, minval=-1.0, maxval=1.0)
        out.append(base.replace(terrain_friction=base.terrain_friction * scale,
                                init_pose=jnp.asarray(init_pose, jnp.float32),
                                init_noise=jnp.asarray(init_noise, jnp.float32)))
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


_JIT: dict = {}


def closed_loop(world, params_b, cp, reference, keys, n_steps: int):
    """vmap over seeds (world params and keys) of `magic_jax.rollout.rollout`, jitted once per world/length.

    The inputs are validated first (`magic_jax.rollout.validate_rollout_inputs`), so bad gains, keys or world
    parameters raise a ``ValueError`` naming the field; a non-finite result raises ``FloatingPointError``.
    """
    keys = validate_rollout_inputs(world, params_b, cp, reference, keys, n_steps)
    batch = {np.shape(x)[:1] for x in jax.tree.leaves(params_b)}
    if batch != {keys.shape[:1]}:
        raise ValueError(f"world params must be stacked with one entry per key (seed_world_params): leading axes "
                         f"{sorted(batch)} for {keys.shape[0]} keys")
    key = (id(world), n_steps)
    if key not in _JIT:
        _JIT[key] = jax.jit(jax.vmap(lambda wp, cp, ref, k: rollout(world, wp, cp, ref, k, n_steps),
                                     in_axes=(0, None, None, 0)))
    traj = _JIT[key](params_b, cp, reference, keys)
    check_finite(traj)
    return jax.tree.map(np.asarray, traj)


def tracking_error_figure(trajs: dict, dt: float, path: str, title: str, marks: dict | None = None,
                          colours=None):
    """Euclidean position error vs time: mean (thick), +-1 std (band), every run (thin), per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = colours or {"pd": "tab:gray", "constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, ax = plt.subplots(figsize=(7.0, 3.8))
    for name, traj in trajs.items():
        err = np.linalg.norm(traj.pose[..., :2] - traj.p_d, axis=-1)
        t = np.arange(err.shape[1]) * dt
        c = colours.get(name, None)
        for e in err:
            ax.plot(t, e, color=c, lw=0.4, alpha=0.15)
        mu, sd = err.mean(0), err.std(0)
        ax.fill_between(t, mu - sd, mu + sd, color=c, alpha=0.2)
        ax.plot(t, mu, color=c, lw=2.0, label=name.replace("_", " "))
    for label, tm in (marks or {}).items():
        ax.axvline(tm, color="k", ls=":", lw=1.0)
        ax.text(tm, ax.get_ylim()[1] * 0.95, f" {label}", va="top", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error ||p - p_d|| [m]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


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


def _stats(traj, dt, B=None, world=None, degradation=None, box=None) -> dict:
    """Per-controller metrics over runs, plus what explains a failure.

    ``singular_steps`` / ``saturated_steps``: steps where the singular-value floor was active / the
    controller-side input limit clipped u. ``max_abs_u``: the largest |u_v|, |u_omega| commanded.
    ``phi_singular_values_median``: singular values of Phi as an (n m, n_theta) matrix, median over runs and
    steps (how far a unit of theta moves B_hat; all 1 for `eq:constant_phi`). With ``B`` (the nominal B_n):
    ``min_sigma_B_hat``, the smallest singular value of B_n + Phi theta_hat reached in each run (statistics
    over runs). With ``world``: ``track_limit_steps``, steps where a track speed sent to the servos (after the
    ``degradation``, if any) exceeded the actuators' ctrlrange, which MuJoCo clamps. With ``box`` (a
    ``u_limits`` value): ``steps_outside_box``, steps whose u lies outside that box.
    """
    m = trajectory_metrics(traj, dt)
    out = {k: seed_statistics(np.asarray(v)) for k, v in m.items()}
    out["position_rmse_per_run"] = [float(x) for x in np.asarray(m["position_rmse"])]
    out["singular_steps"] = int(np.asarray(traj.singular).sum())
    out["saturated_steps"] = int(np.asarray(traj.saturated).sum())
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


def run(seeds, config=None, out_dir="results/mjx_slopes", figures=True, verbose=True) -> dict:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    config = copy.deepcopy(default_config() if config is None else config)
    input_limits(config["u_limits"])           # a bad u_limits fails here, not after the training
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world, base = build_world(config)
    A, B, vp = nominal_model(config)
    basis, info = ensure_basis(config, world, base, A, B, print_fn=lambda s: say(s, flush=True))
    e = config["eval"]
    duration = (e["end_x"] - e["start"][0]) / e["speed"]
    n_steps = int(round(duration / world.dt))
    reference = PositionReference(trajectory=line_trajectory(jnp.asarray(e["start"], jnp.float32), 0.0, e["speed"]),
                                  gains=position_gains(config))
    params_b = seed_world_params(world, base, seeds, [e["start"][0], e["start"][1], 0.0], e["init_noise"],
                                 e["friction_jitter"])
    keys = jnp.stack([jax.random.key(int(s)) for s in seeds])
    controllers = make_controllers(config, A, B, world.dt, basis, info)
    stats, trajs = {}, {}
    t_cross = (config["scene"]["lengths"][0] - e["start"][0]) / e["speed"]
    k_cross, k5 = int(round(t_cross / world.dt)), int(round(5.0 / world.dt))
    segments = {"flagstone": slice(0, k_cross), "gravel_first_5s": slice(k_cross, k_cross + k5),
                "last_5s": slice(n_steps - k5, n_steps)}
    for name in ("constant_phi", "dnn_phi"):
        tc = time.time()
        trajs[name] = closed_loop(world, params_b, controllers[name], reference, keys, n_steps)
        stats[name] = _stats(trajs[name], world.dt, B=B, world=world)
        err2 = np.sum((trajs[name].pose[..., :2] - trajs[name].p_d) ** 2, axis=-1)
        stats[name]["segment_rmse"] = {k: float(np.sqrt(err2[:, sl].mean(1)).mean()) for k, sl in segments.items()}
        say(f"  slopes {name:14s} {time.time() - tc:6.1f} s  position RMSE mean {stats[name]['position_rmse']['mean']:.4f}"
            f" +- {stats[name]['position_rmse']['std']:.4f} m", flush=True)
    c, d = (stats[k]["position_rmse"]["mean"] for k in ("constant_phi", "dnn_phi"))
    improvement = 100.0 * (c - d) / c
    cfg_out = dict(config, sysid={"k1": vp.k1, "tau_v": vp.tau_v, "k2": vp.k2, "tau_omega": vp.tau_omega},
                   checkpoint_step=int(info["step"]), duration_s=duration, n_steps=n_steps,
                   theta_converged=np.asarray(info["theta_converged"]).tolist())
    scenarios = {"slopes": {"controllers": stats, "position_rmse_improvement_pct_dnn_vs_constant": improvement,
                            "paper": {"position_rmse_mean_std": PAPER_RMSE, "improvement_pct": PAPER_IMPROVEMENT_PCT}}}
    summary = summary_dict("mjx_slopes", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    write_summary(out_dir, summary)
    if figures:
        tracking_error_figure(trajs, world.dt, os.path.join(out_dir, "tracking_error.png"),
                              f"MJX slopes: {len(seeds)} runs per controller", marks={"flagstone -> gravel": t_cross})
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary, improvement))
    say(metrics_table(stats, metrics=("position_rmse", "velocity_rmse")))
    return summary


def report_markdown(summary: dict, improvement: float) -> str:
    cfg, body = summary["config"], summary["scenarios"]["slopes"]
    st = body["controllers"]
    rows = ["| controller | position RMSE, ours [m] (mean +- std over runs) | median [p25, p75] | paper [m] |",
            "|---|---|---|---|"]
    for name in ("constant_phi", "dnn_phi"):
        r = st[name]["position_rmse"]
        pm, ps = PAPER_RMSE[name]
        rows.append(f"| {name} | {r['mean']:.3f} +- {r['std']:.3f} | {r['median']:.3f} [{r['p25']:.3f}, {r['p75']:.3f}] "
                    f"| {pm:.3f} +- {ps:.3f} |")
    rows.append(f"| improvement of DNN Phi over constant Phi | {improvement:.0f} % | | {PAPER_IMPROVEMENT_PCT:.0f} % |")
    sy = cfg["sysid"]
    return "\n".join([
        "# Slopes (sec:experiments_mars_slopes_JPL) in MuJoCo/MJX, ours beside the paper", "",
        f"{summary['n_seeds']} runs per controller (paper: 5), straight line across flagstone then gravel, "
        f"{cfg['duration_s']:.1f} s at {cfg['eval']['speed']} m/s; gains of tab:control_coeffs_slopes; "
        f"A_n, B_n from system identification on flat concrete (k1 {sy['k1']:.3f}, tau_v {sy['tau_v']:.3f} s, "
        f"k2 {sy['k2']:.3f}, tau_omega {sy['tau_omega']:.3f} s); DNN Phi trained on 20 min of logged slope driving "
        f"(checkpoint step {cfg['checkpoint_step']}); device {summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        *rows, "",
        "![tracking error](tracking_error.png)", "",
        metrics_table(st, metrics=("position_rmse", "velocity_rmse")), "",
        "## What differs from the paper", "",
        "- Slip emerges from the MuJoCo contact: " + "; ".join(
            f"{n} mu {TERRAINS[n].friction}, shear {TERRAINS[n].shear} s, resistance {TERRAINS[n].resistance} N s/m"
            for n in cfg["scene"]["terrain_names"]) + f" (friction x (1 +- {cfg['eval']['friction_jitter']}) per run), "
        f"{cfg['scene']['cross_slope_deg']} deg cross-slope, grades {cfg['scene']['grades_deg']} deg. The Mars Yard's "
        "slumping gravel, the GVR-Bot and its internal PID are not reproduced, so the absolute errors are ours.",
        "- Position RMSE by segment (mean over runs): " + "; ".join(
            f"{n}: flagstone {st[n]['segment_rmse']['flagstone']:.3f} m, first 5 s on gravel "
            f"{st[n]['segment_rmse']['gravel_first_5s']:.3f} m, last 5 s {st[n]['segment_rmse']['last_5s']:.3f} m"
            for n in ("constant_phi", "dnn_phi")) + ". On the gravel the downhill creep is partly a lateral drift "
        "that a control-matrix correction cannot cancel (the vehicle crabs uphill to hold the line).",
        f"- {summary['n_seeds']} simulated runs instead of 5 hardware runs; the runs differ by start pose and friction "
        "jitter only.",
        f"- Input limits: {cfg['u_limits'] or 'none on the controller side'}; u was clipped by the controller in "
        + ", ".join(f"{st[n]['saturated_steps']}" for n in ('constant_phi', 'dnn_phi')) + " steps (constant / DNN), "
        "and a track speed sent to the servos exceeded their ctrlrange in "
        + ", ".join(f"{st[n]['track_limit_steps']}" for n in ('constant_phi', 'dnn_phi')) + " steps.",
        "- Features come from the project's default encoder on procedural images (no DINO weights here).",
        "- The training log is a random-waypoint driver, not tele-operation; the training step count is ours.", ""])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_seed_args(p)
    p.add_argument("--out", default="results/mjx_slopes")
    args = p.parse_args(argv)
    run(seeds_from_args(p, args), out_dir=args.out)


if __name__ == "__main__":
    main()
