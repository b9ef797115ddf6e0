"""The Ackermann car (`sec:experiments_traxxas`) on the analytic dynamic bicycle: nonlinear PD vs constant Phi vs
DNN Phi on a circle that crosses concrete and grass.

Scenario (``AckermannConfig``): the analytic car of `envs.ackermann_analytic` (the F1TENTH gym's 1/5-scale
constants, `magic_jax.ackermann.CarParams`) on a 16 m x 16 m map, concrete (mu 0.9) for x < 0 and grass
(mu 0.55) for x >= 0, features from the default encoder on the procedural concrete and grass images. A circle of
radius 3 m about the boundary's midpoint at 1.5 m/s (`fig:trajectories_traxxas`) crosses the boundary twice per
lap; 60 s per run, 40 runs per controller differing by the start pose noise, the velocity sensor noise and
the terrain layout (the boundary turned by up to 30 deg and shifted by up to 0.5 m, ``BoundaryLayout``). The
car follows the circle's path (``magic_jax.ackermann.PathReference``: the desired frame at the path point nearest
the car, the speed command the path's own 1.5 m/s); ``--set reference=time`` runs the time-parametrised p_d(t)
of `magic_jax.reference.PositionReference` instead, which runs away for every controller at >= 3 m/s
(docs/ackermann.md). The nominal model is concrete's C_y (the car "identified" on concrete). Gains of
`tab:control_coeffs_ackermann`; the steering is limited to +-0.42 rad in the controller as in the car. Phi
(n_theta = 4) is meta-trained with Algorithm 1 on 30 min of random speed / steering driving over the periodic map.
A speed sweep (1.0 to 3.5 m/s) repeats the circle with 10 runs per point.

Metrics: RMS lateral error e_perp (`eq:e`, in the reference's desired frame: the cross-track distance for the path
reference), RMS v_y, max |e_perp|, RMS e_perp on each terrain, the largest commanded speed, and the lag behind the
trajectory's schedule at the end (t - tau, negative when ahead; path reference only).

    python -m experiments ackermann [--seeds 40] [--set speed_sweep=[1.5]] [--out results/ackermann]
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.ackermann_analytic import AckermannAnalyticWorld
from envs.terrain import TerrainMap, cell_centres, relayout
from experiments import gains as paper_gains
from experiments import harness
from experiments.config import Config, Gains
from magic_jax.ackermann import CarParams, PathReference, lateral_law, path_errors
from magic_jax.basis import constant_phi
from magic_jax.control import make_composite_controller
from magic_jax.interfaces import Obs
from magic_jax.meta_learning import TrainConfig
from magic_jax.metrics import seed_statistics
from magic_jax.reference import PositionGains, PositionReference, circle_trajectory
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.rollout import FixedReference

CONTROLLERS = ("pd", "constant_phi", "dnn_phi")
# the ceiling (not in the paper, docs/choices.md): a basis that knows the terrain under the car, B = (mu / mu_nominal)
# B_n per terrain (exact for the linear tyre: C_y is proportional to mu), read from one-hot terrain features
ORACLES = ("oracle_phi", "oracle_phi_theta0_zero")
PAPER_CLAIM = ("the adaptive controllers converge in e_perp and v_y where nonlinear PD keeps an error when the car "
               "crosses concrete and grass (fig:trajectories_traxxas; no numbers given)")


@dataclasses.dataclass(frozen=True)
class AckermannConfig(Config):
    terrains: tuple = ("concrete", "grass")
    mu: tuple = (0.9, 0.55)            # concrete, grass (grass the more slippery, as in the paper)
    map_size_m: float = 16.0
    cell_size_m: float = 0.25
    radius_m: float = 3.0              # a_y = v^2 / R stays below grass's mu g up to 3.5 m/s (4.1 of 5.4 m/s^2)
    speed: float = 1.5                 # fig:trajectories_traxxas
    reference: str = "path"            # "path": PathReference on the circle's path; "time": p_d(t) (PositionReference)
    duration_s: float = 60.0
    dt: float = 0.05                   # 20 Hz
    init_noise: tuple = (0.05, 0.05, 0.03)
    obs_noise_std: tuple = (0.02, 0.02, 0.01)
    layout_angle_deg: float = 30.0     # per seed: the boundary turned by up to this much ...
    layout_shift_m: float = 0.5        # ... and shifted by up to this much (0, 0: the same layout for every run)
    mu_nominal: float = 0.9            # the nominal model's C_y is concrete's
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("ackermann"))
    speed_sweep: tuple = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5)
    sweep_seeds: int = 10
    image_seed: int = 0
    checkpoint: str = "checkpoints/ackermann"
    data: str = "data/ackermann/car_drive.npz"
    train_results: str = "results/ackermann/train"
    collect_steps: int = 36_000        # 30 min at 20 Hz
    collect_u_low: tuple = (1.0, -0.25)
    collect_u_high: tuple = (3.0, 0.25)
    train: TrainConfig = TrainConfig(steps=1000)   # tab:hyperparameters except steps (CPU budget)
    oracles: tuple = ORACLES           # ceiling rows at the circle's speed (() to skip)


def default_config() -> AckermannConfig:
    return AckermannConfig()


def build_world(config: AckermannConfig, wrap_map: bool = False):
    """(world, params): the car on the concrete | grass map with encoder features (mean of the cells under the
    axles)."""
    from magic_jax.vision.encoders import default_encoder
    from magic_jax.vision.feature_map import build_feature_map
    from magic_jax.vision.terrain_images import generate_terrain, to_float

    n = int(round(config.map_size_m / config.cell_size_m))
    encoder = default_encoder()
    images = jnp.stack([jnp.asarray(to_float(generate_terrain(t, config.image_seed))) for t in config.terrains])
    feature_images = encoder(images)
    half = config.map_size_m / 2
    x = -half + (np.arange(n) + 0.5) * config.cell_size_m
    ids = jnp.asarray(np.broadcast_to((x >= 0).astype(np.int32)[None, :], (n, n)))
    features = build_feature_map(feature_images, ids, (n, n))
    terrain = TerrainMap(terrain_ids=ids, features=features, eta=jnp.ones(len(config.terrains)),
                         cell_size=jnp.float32(config.cell_size_m), origin=jnp.full(2, -half, jnp.float32))
    world = AckermannAnalyticWorld(dt=config.dt, feature_dim=int(features.shape[-1]), wrap_map=wrap_map)
    params = world.default_params(terrain, config.mu).replace(obs_noise_std=jnp.asarray(config.obs_noise_std),
                                                              tiles=jnp.asarray(feature_images, jnp.float32))
    return world, params


@dataclasses.dataclass(frozen=True)
class BoundaryLayout:
    """Per-seed terrain layout: the concrete | grass boundary turned by U[-angle, angle] about the map centre and
    shifted by U[-shift, shift] along its normal (a pure function of the key; grass on the +x side)."""

    angle_deg: float
    shift_m: float

    def __call__(self, params, key):
        k_a, k_s = jax.random.split(key)
        a = jnp.deg2rad(self.angle_deg) * jax.random.uniform(k_a, (), minval=-1.0, maxval=1.0)
        shift = self.shift_m * jax.random.uniform(k_s, (), minval=-1.0, maxval=1.0)
        xy = cell_centres(params.terrain)
        ids = (xy[..., 0] * jnp.cos(a) + xy[..., 1] * jnp.sin(a) >= shift).astype(jnp.int32)
        return params.replace(terrain=relayout(params.terrain, ids, params.tiles))


def oracle_world(world, params):
    """(world, params) with one-hot terrain features (and one-hot tiles, so the per-seed ``BoundaryLayout`` keeps them
    one-hot): the same car, starts and noise, so its runs pair with ``world``'s seed by seed."""
    k = int(params.mu.shape[0])
    onehot = jnp.eye(k, dtype=jnp.float32)
    t = params.terrain
    ow = world.with_feature_dim(k)
    return ow, params.replace(terrain=t.replace(features=onehot[t.terrain_ids]), tiles=onehot.reshape(k, 1, 1, k))


def oracle_controllers(config: AckermannConfig, law, names, eta=None) -> dict:
    """The ceiling rows: the terrain-oracle basis B_j = eta_j B_n per terrain (theta_0 exact, and 0), same gains.

    ``eta``: per terrain, the true control matrix over the nominal one; default mu / mu_nominal (the analytic car's
    linear tyre: C_y, so B, is proportional to mu). The MJX car passes its identified C_y per terrain over the
    nominal C_y (`experiments.mjx_ackermann.oracle_eta`)."""
    from magic_jax.basis import terrain_oracle_basis

    g = config.gains
    common = dict(gamma0=g.gamma0, Q=g.Q, R=g.R, lam=g.lam, law_name="diagonal", u_min=-law.delta_max,
                  u_max=law.delta_max)
    B = law.nominal(Obs(pose=jnp.zeros(3), v=jnp.array([config.speed, 0.0]), x=jnp.zeros(2), features=jnp.zeros(1),
                        terrain=jnp.asarray(0)))[1]
    if eta is None:
        eta = jnp.asarray(config.mu, jnp.float32) / config.mu_nominal
    oracle = terrain_oracle_basis(B, jnp.asarray(eta, jnp.float32))
    k = oracle.shape[-1]
    builders = {"oracle_phi": lambda: make_composite_controller(law, config.dt, oracle, theta0=jnp.ones(k), **common),
                "oracle_phi_theta0_zero": lambda: make_composite_controller(law, config.dt, oracle, **common)}
    unknown = [n for n in names if n not in builders]
    if unknown:
        raise ValueError(f"unknown oracle controllers {unknown}; expected some of {sorted(builders)}")
    return {n: builders[n]() for n in names}


def nominal_law(config: AckermannConfig, car: CarParams):
    g = config.gains
    return lateral_law(car, config.mu_nominal, k_p=g.k_p, k_v=g.k_d)


def make_controllers(config: AckermannConfig, law, basis=None, info=None) -> dict:
    """PD (no adaptation), constant Phi (`eq:constant_phi` for n = 2, m = 1) and DNN Phi, tab:control_coeffs_ackermann."""
    g = config.gains
    common = dict(gamma0=g.gamma0, Q=g.Q, R=g.R, lam=g.lam, law_name="diagonal", u_min=-law.delta_max,
                  u_max=law.delta_max)
    out = {"pd": make_composite_controller(law, config.dt, constant_phi(2, 1), adapt=False, **common),
           "constant_phi": make_composite_controller(law, config.dt, constant_phi(2, 1), **common)}
    if basis is not None:
        out["dnn_phi"] = make_composite_controller(law, config.dt, basis,
                                                   theta0=jnp.asarray(info["theta_converged"], jnp.float32),
                                                   **common)
    return out


def collect_log(config: AckermannConfig, path: str, print_fn=print) -> dict:
    """Random speed / steering driving over the periodic map, logged with the lateral subsystem's residual (each
    interval with its nominal A(v_x), B_n), saved to ``path``; returns the log's metadata."""
    from magic_jax import dataset

    t0 = time.time()
    world, params = build_world(config, wrap_map=True)
    law = nominal_law(config, params.car)
    p = params.replace(init_speed=jnp.float32(1.5))
    log, how = dataset.collect(world, p, jax.random.key(config.image_seed + 1), num_trajectories=1,
                               num_steps=config.collect_steps, model=law, u_low=config.collect_u_low,
                               u_high=config.collect_u_high, hold_s=(0.5, 3.0))
    how.update({"experiment": "ackermann", "config": config.to_dict(),
                "command": "python -m experiments ackermann (collector)"})
    meta = dataset.save_log(path, log, how)
    print_fn(f"logged {config.collect_steps} steps of random car driving in {time.time() - t0:.1f} s -> {path}")
    return meta


def ensure_basis(config: AckermannConfig, world, params, print_fn=print):
    """Phi trained on random driving over the periodic map (logged and trained first if missing); ``world``,
    ``params`` (`build_world`) check the checkpoint's dimensions."""
    from experiments.train import TrainRunConfig

    tcfg = TrainRunConfig(vehicle="ackermann", data=config.data, results=config.train_results, train=config.train)
    return harness.ensure_basis(config.checkpoint, tcfg, make_log=lambda path: collect_log(config, path, print_fn),
                                world=world, law=nominal_law(config, params.car), print_fn=print_fn)


@jax.jit
def replayed_errors(reference: PathReference, poses, p_d):
    """(tau, e_perp) per seed and step for a ``PathReference``: the projections tau replayed from the poses
    (``PathReference.replay``), and e_perp of `eq:e` in the desired frame at tau. Compiled once per number of seeds
    and steps, the reference an argument: every speed and controller run on as many seeds shares it (replayed op by
    op, each call compiled its own scan and some 20 small programs)."""
    tau = jax.vmap(reference.replay)(poses)                                           # (seeds, T)
    psi_d = jax.vmap(jax.vmap(lambda x: reference.sample(x).psi_d))(tau)
    return tau, jax.vmap(jax.vmap(path_errors))(poses, p_d, psi_d)[1]


@jax.jit
def timed_errors(reference, t, poses, p_d):
    """e_perp of `eq:e` per seed and step for a time-parametrised reference: the desired frame at p_d(t), psi_d the
    heading of v_d(t). Compiled once per number of seeds and steps, the reference an argument."""
    _, v_d, _ = jax.vmap(reference.trajectory.desired)(t)
    psi_d = jnp.broadcast_to(jnp.arctan2(v_d[:, 1], v_d[:, 0]), poses.shape[:2])
    return jax.vmap(jax.vmap(path_errors))(poses, p_d, psi_d)[1]


def lateral_metrics(traj, reference, dt: float) -> dict:
    """Per run: RMS e_perp, RMS v_y, max |e_perp|, RMS e_perp on each terrain (NaN where never visited), the largest
    commanded speed u_v and, for a ``PathReference``, the lag behind the schedule at the end (t - tau) [s].

    e_perp is taken in the desired frame the controller used: at the projections tau (replayed from the poses)
    for a ``PathReference`` (`replayed_errors`), at p_d(t) for a time-parametrised reference (`timed_errors`)."""
    n_t = np.shape(traj.pose)[1]
    t = np.arange(n_t) * dt
    poses, p_d = jnp.asarray(traj.pose), jnp.asarray(traj.p_d)
    if isinstance(reference, PathReference):
        tau, e_perp = replayed_errors(reference, poses, p_d)
        lag = {"schedule_lag_s": (t[-1] - np.asarray(tau)[:, -1])}
    else:
        e_perp = timed_errors(reference, jnp.asarray(t), poses, p_d)
        lag = {}
    e_perp = np.asarray(e_perp)
    v_y = np.asarray(traj.v)[..., 1]
    out = {"e_perp_rms": np.sqrt((e_perp**2).mean(1)), "v_y_rms": np.sqrt((v_y**2).mean(1)),
           "e_perp_max": np.abs(e_perp).max(1), "u_v_max": np.asarray(traj.u)[..., 0].max(1), **lag}
    terrain = np.asarray(traj.terrain)
    for k, name in enumerate(("concrete", "grass")):
        on = terrain == k
        out[f"e_perp_rms_{name}"] = np.sqrt(np.where(on, e_perp**2, 0).sum(1) / np.maximum(on.sum(1), 1))
    return out, e_perp


def circle_reference(config, speed: float):
    """(trajectory, reference): the circle of ``config`` (radius_m, reference; the analytic or the MJX car's), followed
    as a path (``PathReference``) or as p_d(t)."""
    traj = circle_trajectory(jnp.zeros(2), config.radius_m, speed)
    if config.reference == "path":
        return traj, PathReference(trajectory=traj)
    if config.reference == "time":
        return traj, PositionReference(trajectory=traj, gains=PositionGains())
    raise ValueError(f"reference must be 'path' or 'time', got {config.reference!r}")


def circle_start(config, params, speed: float):
    """The world params of a circle run: start on the circle heading along it at ``speed``, with the start noise."""
    return params.replace(init_pose=jnp.array([config.radius_m, 0.0, jnp.pi / 2], jnp.float32),
                          init_speed=jnp.float32(speed), init_noise=jnp.asarray(config.init_noise, jnp.float32))


def circle_sweep_target(config, world, params, controllers: dict, names, randomize,
                        fixed_reference=harness.fixed_reference):
    """The common tail of both cars' ``sweep_target``: the named controllers, the circle at ``config.speed`` (made
    a reference maker by ``fixed_reference``, as the car's ``run`` makes it), the run length, the on-device metrics
    and the per-seed layout."""
    unknown = [n for n in names if n not in controllers]
    if unknown:
        raise ValueError(f"unknown controllers {unknown}; the car has {list(controllers)}")
    _, ref = circle_reference(config, config.speed)
    n_steps = int(round(config.duration_s / config.dt))
    return (world, circle_start(config, params, config.speed), {n: controllers[n] for n in names},
            fixed_reference(ref), n_steps, sweep_metrics, randomize)


def sweep_metrics(traj) -> dict:
    """Per-run metrics of a sweep, computed on the device: RMS distance to the reference point p_d (with the path
    reference, the RMS of e_perp: e_par is zero at the projection), RMS v_y and max distance."""
    d = jnp.linalg.norm(traj.pose[..., :2] - traj.p_d, axis=-1)
    return {"e_perp_rms": jnp.sqrt(jnp.mean(d**2, axis=-1)), "v_y_rms": jnp.sqrt(jnp.mean(traj.v[..., 1] ** 2, axis=-1)),
            "e_perp_max": jnp.max(d, axis=-1)}


def sweep_target(config, scenario: str, names, cache: dict):
    """What `experiments.sweep` runs at one point (see `experiments.sim_study.sweep_target`); scenario "circle"."""
    config = AckermannConfig.coerce(config)
    if scenario != "circle":
        raise ValueError(f"unknown scenario {scenario!r} for ackermann; expected 'circle'")
    if config.reference != "path":
        raise ValueError("sweeps of the car measure e_perp as the distance to p_d, which needs reference='path'")
    wkey = json.dumps(["world", config.map_size_m, config.cell_size_m, config.dt, config.image_seed, config.terrains],
                      default=str)
    if wkey not in cache:
        cache[wkey] = build_world(config)
    world, params = cache[wkey]
    params = params.replace(mu=jnp.asarray(config.mu, jnp.float32),
                            obs_noise_std=jnp.asarray(config.obs_noise_std, jnp.float32))
    if "basis" not in cache:
        cache["basis"] = ensure_basis(config, world, params)
    basis, info = cache["basis"]
    law = nominal_law(config, params.car)
    return circle_sweep_target(config, world, params, make_controllers(config, law, basis, info), names,
                               BoundaryLayout(config.layout_angle_deg, config.layout_shift_m), FixedReference)


def run(seeds, config=None, out_dir="results/ackermann", figures=True, verbose=True) -> dict:
    config = AckermannConfig.coerce(config)
    circle_reference(config, config.speed)      # an unknown reference fails here, before any work
    if config.speed_sweep:
        harness.seed_count(config.sweep_seeds, "sweep_seeds")
    seeds = [int(s) for s in seeds]
    harness.seed_keys(seeds)
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world, params = build_world(config)
    basis, info = ensure_basis(config, world, params, print_fn=lambda s: say(s, flush=True))
    law = nominal_law(config, params.car)
    controllers = make_controllers(config, law, basis, info)
    n_steps = int(round(config.duration_s / config.dt))

    # the sweep's seeds are the first sweep_seeds: the circle runs in calls of that many seeds, so the sweep's
    # speeds reuse its compiled loops (harness.run_in_batches; PD and constant Phi bit for bit as one call, DNN Phi
    # to float32 rounding: docs/ackermann.md)
    sweep_batch = min(config.sweep_seeds, len(seeds)) if config.speed_sweep else None
    # Where the ceiling runs, PD and constant Phi run with its world (harness.constant_on_ceiling_world: the same
    # runs bit for bit), so they and the ceiling share one compiled loop; the ceiling runs in calls of sweep_batch
    # seeds too (its rows bit for bit as one call).
    ceiling = oracle_controllers(config, law, config.oracles) if config.oracles else {}
    circle_groups = sweep_groups = [(world, params, controllers, "")]
    if ceiling:
        ow, op = oracle_world(world, params)
        moved, kept = harness.constant_on_ceiling_world(controllers, int(op.terrain.features.shape[-1]))
        circle_groups = [(world, params, kept, ""), (ow, op, {**moved, **ceiling}, " (ceiling world)")]
        sweep_groups = [(world, params, kept, ""), (ow, op, moved, " (ceiling world)")]

    def evaluate(speed, run_seeds, keep, groups, order):
        """Stats, trajectories and per-run metrics, in ``order``, of ``groups``' controllers on the circle at
        ``speed``."""
        _, ref = circle_reference(config, speed)
        per_run = {}

        def stats_fn(name, traj):
            m, e = lateral_metrics(traj, ref, config.dt)
            per_run[name] = (m, e)
            return {**{k: seed_statistics(v) for k, v in m.items()}, **harness.step_counts(traj)}

        # the circle as an argument of the compiled loop: every speed of the sweep shares one compilation
        stats, trajs = harness.evaluate_groups([(w, circle_start(config, p, speed), cs, suffix)
                                                for w, p, cs, suffix in groups],
                                               FixedReference(ref), run_seeds, n_steps, order=order,
                                               randomize=BoundaryLayout(config.layout_angle_deg,
                                                                        config.layout_shift_m),
                                               stats_fn=stats_fn, label=f"circle {speed} m/s", say=say,
                                               metric="e_perp_rms", keep=keep, batch_size=sweep_batch)
        return stats, trajs, harness.in_order(per_run, order)

    stats, trajs, per_run = evaluate(config.speed, seeds, figures, circle_groups, [*controllers, *ceiling])
    sweep, sweep_u_v = {}, {}
    for speed in config.speed_sweep:
        st, _, _ = evaluate(float(speed), seeds[:config.sweep_seeds], False, sweep_groups, list(controllers))
        sweep[f"{float(speed):g}"] = {k: v["e_perp_rms"] for k, v in st.items()}
        sweep_u_v[f"{float(speed):g}"] = {k: v["u_v_max"] for k, v in st.items()}
    pd = stats["pd"]["e_perp_rms"]["median"]
    reductions = {k: harness.reduction_pct(pd, stats[k]["e_perp_rms"]["median"]) for k in controllers if k != "pd"}
    e_runs = {k: np.asarray(v[0]["e_perp_rms"]) for k, v in per_run.items()}
    scenarios = {"circle": {"controllers": stats, "e_perp_rms_reduction_pct_vs_pd": reductions,
                            "reductions_vs_pd": (harness.reductions_with_ceiling(e_runs, "pd", "oracle_phi")
                                                 if len(seeds) > 1 else {}),
                            "reductions_vs_constant": (harness.reductions_with_ceiling(e_runs, "constant_phi",
                                                                                       "oracle_phi")
                                                       if len(seeds) > 1 else {}),
                            "paper": PAPER_CLAIM},
                 "speed_sweep": {"seeds": seeds[:config.sweep_seeds], "e_perp_rms_by_speed": sweep,
                                 "u_v_max_by_speed": sweep_u_v}}
    cfg_out = dict(config.to_dict(), checkpoint_step=int(info["step"]), n_steps=n_steps,
                   C_y_nominal=float(law.C_y), car=jax.tree.map(float, dataclasses.asdict(params.car)))
    summary = summary_dict("ackermann", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    harness.attach_sensitivity(summary, out_dir, "sensitivity_ackermann")
    write_summary(out_dir, summary)
    if figures:
        figure(trajs, per_run, config, os.path.join(out_dir, "trajectories.png"))
        adaptation_figure(trajs, config, os.path.join(out_dir, "adaptation.png"))
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    say(metrics_table(stats, metrics=("e_perp_rms", "v_y_rms", "e_perp_max")))
    return summary


def figure(trajs, per_run, config, path):
    """e_perp and v_y over time, run 0 and the mean over runs, like `fig:trajectories_traxxas`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"pd": "tab:gray", "constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for name, traj in trajs.items():
        e = per_run[name][1]
        t = np.arange(e.shape[1]) * config.dt
        axes[0].plot(t, e.mean(0), color=colours.get(name), label=name.replace("_", " "))
        axes[1].plot(t, np.asarray(traj.v)[..., 1].mean(0), color=colours.get(name))
    grass = np.asarray(next(iter(trajs.values())).terrain)[0] == 1
    for ax in axes:
        ax.fill_between(t, 0, 1, where=grass, transform=ax.get_xaxis_transform(), color="tab:green", alpha=0.1, lw=0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("e_perp [m] (mean over runs)")
    axes[1].set_ylabel("v_y^B [m/s]")
    axes[1].set_xlabel("t [s] (shaded: grass under the car)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    harness.save_figure(fig, path)


def adaptation_figure(trajs, config, path):
    """theta_hat and Phi theta_hat (lateral entry) of run 0 as the car crosses terrains, like
    `fig:adaptation_traxxas_NN`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 5), sharex=True)
    for col, name in enumerate(("constant_phi", "dnn_phi")):
        if name not in trajs:
            continue
        traj = trajs[name]
        t = np.arange(np.shape(traj.theta)[1]) * config.dt
        axes[0, col].plot(t, np.asarray(traj.theta)[0])
        axes[1, col].plot(t, np.asarray(traj.phi_theta)[0, :, 0, 0], label="(Phi theta)_v_y")
        axes[1, col].plot(t, np.asarray(traj.phi_theta)[0, :, 1, 0], label="(Phi theta)_omega")
        grass = np.asarray(traj.terrain)[0] == 1
        for ax in axes[:, col]:
            ax.fill_between(t, 0, 1, where=grass, transform=ax.get_xaxis_transform(), color="tab:green",
                            alpha=0.1, lw=0)
            ax.grid(alpha=0.3)
        axes[0, col].set_title(name.replace("_", " "))
        axes[1, col].set_xlabel("t [s] (shaded: grass)")
    axes[0, 0].set_ylabel("theta_hat")
    axes[1, 0].set_ylabel("Phi theta_hat")
    axes[1, 0].legend(fontsize=8)
    fig.tight_layout()
    harness.save_figure(fig, path)


def report_markdown(summary: dict) -> str:
    cfg, body = summary["config"], summary["scenarios"]
    st = body["circle"]["controllers"]
    metrics = ("e_perp_rms", "v_y_rms", "e_perp_max", "e_perp_rms_concrete", "e_perp_rms_grass",
               *(k for k in ("u_v_max", "schedule_lag_s") if k in next(iter(st.values()))))
    red = body["circle"]["e_perp_rms_reduction_pct_vs_pd"]
    sweep = body["speed_sweep"]["e_perp_rms_by_speed"]
    names = list(next(iter(sweep.values())))
    u_v = body["speed_sweep"].get("u_v_max_by_speed", {})
    sweep_rows = ["| speed [m/s] | " + " | ".join(f"{n} RMS e_perp median [m]" for n in names)
                  + "".join(f" | {n} max u_v median [m/s]" for n in names if u_v) + " |",
                  "|---|" + "---|" * len(names) * (2 if u_v else 1)]
    for speed, row in sweep.items():
        sweep_rows.append(f"| {speed} | " + " | ".join(f"{row[n]['median']:.4f}" for n in names)
                          + "".join(f" | {u_v[speed][n]['median']:.2f}" for n in names if u_v) + " |")
    return "\n".join([
        "# Ackermann car (sec:experiments_traxxas) on the analytic dynamic bicycle, ours beside the paper", "",
        f"{summary['n_seeds']} runs per controller ({harness.seed_text(summary['seeds'])}; rerun with `make eval "
        f"SEED_LIST=...`): a {cfg['radius_m']} m circle at {cfg['speed']} m/s for "
        f"{cfg['duration_s']} s crossing {cfg['terrains'][0]} (mu {cfg['mu'][0]}) and {cfg['terrains'][1]} "
        f"(mu {cfg['mu'][1]}); nominal C_y {cfg['C_y_nominal']:.0f} N/rad (mu {cfg['mu_nominal']}); gains of "
        f"tab:control_coeffs_ackermann; DNN Phi checkpoint step {cfg['checkpoint_step']}; device "
        f"{summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        metrics_table(st, metrics=metrics), "",
        "Median RMS e_perp reduction vs nonlinear PD: " + ", ".join(f"{k} {v:.0f} %" for k, v in red.items()) + ".",
        "", f"Paper: {body['circle']['paper']}.", "",
        *_ceiling_text(body["circle"]),
        f"## Speed sweep ({len(body['speed_sweep']['seeds'])} runs per point)", "", *sweep_rows, "",
        "![e_perp and v_y](trajectories.png) ![adaptation](adaptation.png)", "",
        *harness.sensitivity_lines(summary, "sensitivity_ackermann",
                                   "python -m experiments sensitivity --set target=ackermann"),
        "## What differs from the paper", "",
        "- The car is the analytic dynamic bicycle with the F1TENTH gym's 1/5-scale constants (the paper gives no "
        "m, I_z, L, C_y); tyre forces saturate at mu F_z; the circle radius, terrain friction and run count are ours.",
        f"- Runs differ by start pose noise, velocity sensor noise and the boundary's angle (+-{cfg['layout_angle_deg']}"
        f" deg) and offset (+-{cfg['layout_shift_m']} m).",
        (f"- The car follows the circle as a path (reference '{cfg['reference']}'): the desired frame sits at the "
         "path point nearest the car, and the speed law (ours; the paper gives none) commands the path's own speed. "
         "Following p_d(t) instead (`--set reference=time`) makes a car pushed outward speed up to keep its angle, "
         "which raises its lateral acceleration demand and runs away for every controller at >= 3 m/s "
         "(docs/ackermann.md)." if cfg.get("reference", "time") == "path" else
         "- The car tracks the time-parametrised p_d(t); the speed law u_v = |v_d| - k_s e_par (correction clipped "
         "to +-1.5 m/s) is ours: the paper's speed controller is not given."), ""])


ORACLE_TEXT = ("B = (mu / mu_nominal) B_n per terrain (exact for the linear tyre, C_y proportional to mu)")


def _ceiling_text(circle: dict, oracle_text: str = ORACLE_TEXT) -> list:
    """The ceiling's section: RMS e_perp reductions vs PD and vs constant Phi, bootstrap intervals, shares (none
    without the ceiling's rows, ``oracles=[]``, or with one run)."""
    if not circle.get("reductions_vs_pd") or "oracle_phi" not in circle["controllers"]:
        return []
    return ["## Ceiling (not in the paper)", "",
            f"`oracle_phi`: a basis that knows the terrain under the car (one-hot features), {oracle_text}, "
            "theta_0 exact; `oracle_phi_theta0_zero`: "
            "theta_0 = 0. Same gains and seeds. RMS e_perp reductions, paired bootstrap 95 % intervals over the runs.",
            "", "Against PD:", "", harness.reductions_table(circle["reductions_vs_pd"], "PD"), "", "Against constant Phi:", "",
            harness.reductions_table(circle["reductions_vs_constant"]), "",
            *(["The ceiling does not beat constant Phi here (median RMS e_perp "
               f"{circle['controllers']['oracle_phi']['e_perp_rms']['median']:.4f} m against "
               f"{circle['controllers']['constant_phi']['e_perp_rms']['median']:.4f} m). The likely reason, not tested "
               "separately: the terrain changes A(v_x) as well as B (both scale with C_y, so with mu), and Phi(x, E) u "
               "corrects B only, so knowing the true B leaves A's error, which a freely adapted B can partly absorb. "
               "An exact ceiling for the car would need a correction of A too, which the paper's structure does not "
               "have.", ""]
              if circle["controllers"]["oracle_phi"]["e_perp_rms"]["median"]
              >= circle["controllers"]["constant_phi"]["e_perp_rms"]["median"] else [])]


def main(argv=None):
    """``python -m experiments.ackermann ...`` is ``python -m experiments ackermann ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["ackermann", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
