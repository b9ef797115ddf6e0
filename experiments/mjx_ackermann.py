"""The Ackermann car (`sec:experiments_traxxas`) in MuJoCo physics (MJX): system identification, then nonlinear PD vs
constant Phi vs DNN Phi on a circle that crosses concrete and grass.

1. **System identification** on flat concrete, as the paper identifies its car (``identify``): tau_v (and the speed
   gain) from speed steps (`magic_jax.sysid.fit_first_order_gn`), and the cornering stiffness C_y of
   `eq:simplified_dynamics_traxxas` at each speed of ``sysid_speeds`` from small random steering
   (`magic_jax.sysid.fit_cornering_stiffness`, output error). C_y grows with v_x here: the MJX car's lateral
   forces come from the soft friction constraint of each wheel's contact, which acts like a damper on the
   contact's sideways creep, so C_y = F_y / alpha grows with v_x. Grass is fitted too, for the report. The nominal
   model is the paper's, with the C_y fitted on concrete at the circle's speed.
2. **DNN Phi**: Algorithm 1 on random speed / steering driving of the MJX car over the concrete | grass map
   (``collect_trajectories`` runs of ``collect_steps`` steps from random start poses; its key is not an evaluation
   seed's). Off the map the border cells extend each half-plane, so a car that wanders off still reads the
   terrain it is on.
3. **Circle**: as `experiments.ackermann` (3 m radius about the boundary's midpoint, 1.5 m/s, 60 s, 40 runs
   differing by start pose noise, velocity sensor noise and the boundary's angle and offset), gains of
   `tab:control_coeffs_ackermann`; a speed sweep over ``speed_sweep`` with ``sweep_seeds`` runs per point.

    python -m experiments mjx_ackermann [--seeds 40] [--set speed_sweep=[]] [--out results/mjx_ackermann]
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

from envs.mjx_ackermann import MjxCarWorld, car_scene
from envs.terrain import TerrainMap, cell_centres, relayout
from experiments import ackermann as analytic
from experiments import gains as paper_gains
from experiments import harness
from experiments.config import Config, Gains
from magic_jax.ackermann import LateralLaw
from magic_jax.meta_learning import TrainConfig
from magic_jax.metrics import seed_statistics
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.sysid import fit_cornering_stiffness, fit_first_order_gn

PAPER_CLAIM = analytic.PAPER_CLAIM


@dataclasses.dataclass(frozen=True)
class MjxAckermannConfig(Config):
    terrains: tuple = ("concrete", "grass")   # friction 0.9 / 0.55, shear 0.02 / 0.2 s (envs.mjx_scenes.TERRAINS)
    map_size_m: float = 16.0
    cell_size_m: float = 0.25
    radius_m: float = 3.0
    speed: float = 1.5
    reference: str = "path"            # as experiments.ackermann: "path" (PathReference) or "time" (p_d(t))
    duration_s: float = 60.0
    dt: float = 0.05
    init_noise: tuple = (0.05, 0.05, 0.03)
    obs_noise_std: tuple = (0.02, 0.02, 0.01)
    layout_angle_deg: float = 30.0
    layout_shift_m: float = 0.5
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("ackermann"))
    speed_sweep: tuple = (1.0, 2.5)
    sweep_seeds: int = 10
    sysid_speeds: tuple = (1.0, 1.5, 2.0, 2.5, 3.0)
    sysid_duration_s: float = 15.0
    sysid_steer: float = 0.05          # [rad] amplitude of the random held steering (small-angle model)
    image_seed: int = 0
    checkpoint: str = "checkpoints/mjx_ackermann"
    data: str = "data/mjx_ackermann/car_drive.npz"
    train_results: str = "results/mjx_ackermann/train"
    collect_trajectories: int = 12
    collect_steps: int = 3000          # 12 x 150 s = 30 min at 20 Hz; each run's last 20 % validates (>= 30 s windows)
    collect_spread: tuple = (4.0, 4.0, 3.1416)   # std of the random start pose about the map centre
    collect_u_low: tuple = (1.0, -0.25)
    collect_u_high: tuple = (3.0, 0.25)
    train: TrainConfig = TrainConfig(steps=1000, val_fraction=0.2)   # tab:hyperparameters except steps (CPU budget)
    oracles: tuple = analytic.ORACLES  # ceiling rows at the circle's speed (() to skip); `oracle_eta`


def default_config() -> MjxAckermannConfig:
    return MjxAckermannConfig()


def build_world(config: MjxAckermannConfig):
    """(world, params): the MJX car on a map of concrete for x < 0 and grass for x >= 0."""
    n = int(round(config.map_size_m / config.cell_size_m))
    half = config.map_size_m / 2
    x = -half + (np.arange(n) + 0.5) * config.cell_size_m
    ids = np.broadcast_to((x >= 0).astype(np.int32)[None, :], (n, n)).copy()
    scene = car_scene(ids, terrain_names=tuple(config.terrains), cell_size=config.cell_size_m,
                      origin=(-half, -half), image_seed=config.image_seed)
    world = MjxCarWorld(scene, dt=config.dt)
    return world, world.default_params(obs_noise_std=np.asarray(config.obs_noise_std, np.float32))


@dataclasses.dataclass(frozen=True)
class MjxBoundaryLayout:
    """`experiments.ackermann.BoundaryLayout` for the MJX car's params (terrain ids and feature map redrawn)."""

    angle_deg: float
    shift_m: float

    def __call__(self, params, key):
        terrain = TerrainMap(terrain_ids=params.terrain_map, features=params.feature_map,
                             eta=jnp.ones(params.terrain_friction.shape[-1]), cell_size=params.cell_size,
                             origin=params.origin)
        k_a, k_s = jax.random.split(key)
        a = jnp.deg2rad(self.angle_deg) * jax.random.uniform(k_a, (), minval=-1.0, maxval=1.0)
        shift = self.shift_m * jax.random.uniform(k_s, (), minval=-1.0, maxval=1.0)
        xy = cell_centres(terrain)
        ids = (xy[..., 0] * jnp.cos(a) + xy[..., 1] * jnp.sin(a) >= shift).astype(jnp.int32)
        t = relayout(terrain, ids, params.tiles)
        return params.replace(terrain_map=t.terrain_ids, feature_map=t.features)


# ------------------------------------------------------------------------------------------ identification

def open_loop(world: MjxCarWorld):
    """Jitted (params batch, us (E, T, 2)) -> (v (E, T+1, 3) true body velocities, delta (E, T) applied steering)."""
    def roll(p, us):
        st = world.reset(p, jax.random.PRNGKey(0))
        v0 = world.body_velocity(st.data.qpos, st.data.qvel)

        def f(st, u):
            st = world.step(p, st, u)
            return st, (world.body_velocity(st.data.qpos, st.data.qvel), st.delta)

        vs, ds = jax.lax.scan(f, st, us)[1]
        return jnp.concatenate([v0[None], vs]), ds

    return jax.jit(jax.vmap(roll))


def _held(rng, amplitude, n, hold=(4, 16)):
    out = []
    while len(out) < n:
        out += [rng.uniform(-amplitude, amplitude)] * int(rng.integers(*hold))
    return np.array(out[:n])


def identify(config: MjxAckermannConfig, world: MjxCarWorld, params) -> dict:
    """tau_v and speed gain from speed steps on concrete; C_y(v_x) on concrete and grass from small random
    steering at each of ``sysid_speeds``; an affine fit C_y = c0 + c1 v_x on concrete. Pure function of the config
    (a fixed NumPy stream for the inputs)."""
    T = int(round(config.sysid_duration_s / config.dt))
    rng = np.random.default_rng(2024)
    steps = np.repeat(np.array([1.0, 2.0, 1.5, 3.0, 1.0, 2.5]), int(np.ceil(T / 6)))[:T]
    runs = [(0, 1.0, np.stack([steps, np.zeros(T)], 1))]
    for k, _ in enumerate(config.terrains):
        for v in config.sysid_speeds:
            runs.append((k, float(v), np.stack([np.full(T, v), _held(rng, config.sysid_steer, T)], 1)))
    ps = [params.replace(init_speed=jnp.float32(v0), obs_noise_std=jnp.zeros(3),
                         terrain_map=jnp.full(params.terrain_map.shape, k, jnp.int32),
                         feature_map=jnp.asarray(world.scene.feature_map_for(np.full(params.terrain_map.shape, k))))
          for k, v0, _ in runs]
    P = jax.tree.map(lambda *a: jnp.stack(a), *ps)
    vs, ds = (np.asarray(a, np.float64) for a in open_loop(world)(P, jnp.asarray(np.stack([r[2] for r in runs]),
                                                                               jnp.float32)))
    lag = fit_first_order_gn(vs[0, :, 0], runs[0][2][:, 0], config.dt)
    ids = world.ids
    L = ids.l_f + ids.l_r
    fits = {name: [] for name in config.terrains}
    for i, (k, v, _) in enumerate(runs[1:], start=1):
        f = fit_cornering_stiffness(vs[i, :, 1:], ds[i], vs[i, :-1, 0], config.dt, ids.mass, ids.I_z, L)
        fits[config.terrains[k]].append(f.as_dict())
    conc = fits[config.terrains[0]]
    c1, c0 = np.polyfit([f["v_x"] for f in conc], [f["C_y"] for f in conc], 1)
    return {"tau_v": lag.tau, "speed_gain": lag.gain, "speed_fit": lag.as_dict(), "cornering": fits,
            "C_y_affine": {"c0": float(c0), "c1": float(c1), "terrain": config.terrains[0]},
            "C_y_nominal": float(c0 + c1 * config.speed),
            "car": {"mass": ids.mass, "I_z": ids.I_z, "l_f": ids.l_f, "l_r": ids.l_r, "track_width": ids.track_width,
                    "wheel_radius": ids.wheel_radius},
            "responses": {"speed_step_v_x": vs[0, :, 0].tolist(), "speed_step_u_v": runs[0][2][:, 0].tolist()}}


def nominal_law(config: MjxAckermannConfig, sysid: dict) -> LateralLaw:
    """`eq:controller_traxxas_adapt` with the identified car: C_y of concrete at the circle's speed, tau_v."""
    car, g = sysid["car"], config.gains
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return LateralLaw(C_y=f(sysid["C_y_nominal"]), mass=f(car["mass"]), I_z=f(car["I_z"]),
                      L=f(car["l_f"] + car["l_r"]), tau_v=f(sysid["tau_v"]), k_p=f(g.k_p), k_v=f(g.k_d),
                      delta_max=f(0.42))


def oracle_eta(config: MjxAckermannConfig, sysid: dict) -> np.ndarray:
    """Per terrain, the ceiling's B over B_n: the identified C_y of that terrain at the circle's speed (linear in
    v_x between the identification speeds) over the nominal C_y (B of eq:simplified_dynamics_traxxas is
    proportional to C_y)."""
    eta = []
    for name in config.terrains:
        fits = sorted(sysid["cornering"][name], key=lambda f: f["v_x"])
        c = np.interp(config.speed, [f["v_x"] for f in fits], [f["C_y"] for f in fits])
        eta.append(c / sysid["C_y_nominal"])
    return np.asarray(eta, np.float32)


def oracle_world(world: MjxCarWorld, params):
    """(world, params) with one-hot terrain features and one-hot tiles (so the per-seed layout keeps them one-hot):
    the same car, scene, noise and starts, so its runs pair with ``world``'s seed by seed."""
    ow = MjxCarWorld(world.scene.one_hot(), dt=world.dt)
    op = ow.default_params()
    return ow, params.replace(feature_map=op.feature_map, tiles=op.tiles)


# --------------------------------------------------------------------------------------------- training

def collect_log(config: MjxAckermannConfig, world, params, law, path: str, print_fn=print) -> dict:
    """Random speed / steering driving of the MJX car from random start poses over the map, with the lateral
    residual of each interval (its nominal A(v_x), B_n), saved to ``path``."""
    from magic_jax import dataset

    t0 = time.time()
    p = params.replace(init_speed=jnp.float32(2.0), init_noise=jnp.asarray(config.collect_spread, jnp.float32))
    log, how = dataset.collect(world, p, jax.random.key(config.image_seed + 7), num_trajectories=config.collect_trajectories,
                               num_steps=config.collect_steps, model=law, u_low=config.collect_u_low,
                               u_high=config.collect_u_high, hold_s=(0.5, 3.0))
    how.update({"experiment": "mjx_ackermann", "config": config.to_dict(),
                "command": "python -m experiments mjx_ackermann (collector)"})
    meta = dataset.save_log(path, log, how)
    print_fn(f"logged {config.collect_trajectories} x {config.collect_steps} steps of random MJX car driving in "
             f"{time.time() - t0:.1f} s -> {path}")
    return meta


def ensure_basis(config: MjxAckermannConfig, world, params, law, print_fn=print):
    from experiments.train import TrainRunConfig

    tcfg = TrainRunConfig(vehicle="mjx_ackermann", data=config.data, results=config.train_results, train=config.train)
    return harness.ensure_basis(config.checkpoint, tcfg,
                                make_log=lambda path: collect_log(config, world, params, law, path, print_fn),
                                world=world, law=law, print_fn=print_fn)


# ------------------------------------------------------------------------------------------- experiment

def sweep_target(config, scenario: str, names, cache: dict):
    """What `experiments.sweep` runs at one point (see `experiments.sim_study.sweep_target`); scenario "circle".
    The car is identified once per sweep (identification and basis are cached between points)."""
    config = MjxAckermannConfig.coerce(config)
    if scenario != "circle":
        raise ValueError(f"unknown scenario {scenario!r} for mjx_ackermann; expected 'circle'")
    if config.reference != "path":
        raise ValueError("sweeps of the car measure e_perp as the distance to p_d, which needs reference='path'")
    wkey = json.dumps(["world", config.terrains, config.map_size_m, config.cell_size_m, config.dt, config.image_seed],
                      default=str)
    if wkey not in cache:
        world, params = build_world(config)
        cache[wkey] = (world, params, identify(config, world, params))
    world, params, sysid = cache[wkey]
    params = params.replace(obs_noise_std=jnp.asarray(config.obs_noise_std, jnp.float32))
    law = nominal_law(config, sysid)
    if "basis" not in cache:
        cache["basis"] = ensure_basis(config, world, params, law)
    basis, info = cache["basis"]
    return analytic.circle_sweep_target(config, world, params, analytic.make_controllers(config, law, basis, info),
                                        names, MjxBoundaryLayout(config.layout_angle_deg, config.layout_shift_m))


def run(seeds, config=None, out_dir="results/mjx_ackermann", figures=True, verbose=True) -> dict:
    config = MjxAckermannConfig.coerce(config)
    analytic.circle_reference(config, config.speed)      # an unknown reference fails here, before any work
    seeds = [int(s) for s in seeds]
    harness.seed_keys(seeds)
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world, params = build_world(config)
    sysid = identify(config, world, params)
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_text(os.path.join(out_dir, "sysid.json"), json.dumps(sysid, indent=1))
    say(f"sysid: tau_v {sysid['tau_v']:.3f} s, speed gain {sysid['speed_gain']:.3f}, C_y = "
        f"{sysid['C_y_affine']['c0']:.1f} + {sysid['C_y_affine']['c1']:.1f} v_x N/rad on concrete "
        f"({time.time() - t0:.0f} s)", flush=True)
    law = nominal_law(config, sysid)
    basis, info = ensure_basis(config, world, params, law, print_fn=lambda s: say(s, flush=True))
    controllers = analytic.make_controllers(config, law, basis, info)
    n_steps = int(round(config.duration_s / config.dt))
    layout = MjxBoundaryLayout(config.layout_angle_deg, config.layout_shift_m)

    def evaluate(speed, run_seeds, keep, world=world, params=params, controllers=controllers, label=""):
        _, ref = analytic.circle_reference(config, speed)
        p = analytic.circle_start(config, params, speed)
        per_run = {}

        def stats_fn(name, traj):
            m, e = analytic.lateral_metrics(traj, ref, config.dt)
            per_run[name] = (m, e)
            return {**{k: seed_statistics(v) for k, v in m.items()}, **harness.step_counts(traj)}

        stats, trajs = harness.evaluate(world, p, controllers, harness.fixed_reference(ref), run_seeds, n_steps,
                                        randomize=layout, stats_fn=stats_fn, label=f"MJX circle {speed} m/s{label}",
                                        say=say, metric="e_perp_rms", keep=keep)
        return stats, trajs, per_run

    stats, trajs, per_run = evaluate(config.speed, seeds, keep=figures)
    eta = oracle_eta(config, sysid)
    if config.oracles:
        ow, op = oracle_world(world, params)
        ostats, otrajs, oper = evaluate(config.speed, seeds, keep=figures, world=ow, params=op,
                                        controllers=analytic.oracle_controllers(config, law, config.oracles, eta),
                                        label=" (ceiling)")
        stats.update(ostats)
        trajs.update(otrajs)
        per_run.update(oper)
    sweep = {}
    for speed in config.speed_sweep:
        st, _, _ = evaluate(float(speed), seeds[:config.sweep_seeds], keep=False)
        sweep[f"{float(speed):g}"] = {k: v["e_perp_rms"] for k, v in st.items()}
    pd = stats["pd"]["e_perp_rms"]["median"]
    reductions = {k: harness.reduction_pct(pd, stats[k]["e_perp_rms"]["median"]) for k in controllers if k != "pd"}
    e_runs = {k: np.asarray(v[0]["e_perp_rms"]) for k, v in per_run.items()}
    scenarios = {"circle": {"controllers": stats, "e_perp_rms_reduction_pct_vs_pd": reductions,
                            "reductions_vs_pd": (harness.reductions_with_ceiling(e_runs, "pd", "oracle_phi")
                                                 if len(seeds) > 1 else {}),
                            "reductions_vs_constant": (harness.reductions_with_ceiling(e_runs, "constant_phi",
                                                                                       "oracle_phi")
                                                       if len(seeds) > 1 else {}),
                            "oracle_eta": {n: float(x) for n, x in zip(config.terrains, eta)},
                            "paper": PAPER_CLAIM},
                 "speed_sweep": {"seeds": seeds[:config.sweep_seeds], "e_perp_rms_by_speed": sweep}}
    sysid_short = {k: v for k, v in sysid.items() if k != "responses"}
    cfg_out = dict(config.to_dict(), checkpoint_step=int(info["step"]), n_steps=n_steps,
                   C_y_nominal=float(law.C_y), sysid=sysid_short)
    summary = summary_dict("mjx_ackermann", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    write_summary(out_dir, summary)
    if figures:
        analytic.figure(trajs, per_run, config, os.path.join(out_dir, "trajectories.png"))
        analytic.adaptation_figure(trajs, config, os.path.join(out_dir, "adaptation.png"))
        sysid_figure(sysid, config, os.path.join(out_dir, "sysid.png"))
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    say(metrics_table(stats, metrics=("e_perp_rms", "v_y_rms", "e_perp_max")))
    return summary


def sysid_figure(sysid: dict, config, path: str):
    """The speed step response beside its first-order fit, and C_y against v_x per terrain with the affine fit."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from magic_jax.sysid import simulate_first_order

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    v = np.asarray(sysid["responses"]["speed_step_v_x"])
    u = np.asarray(sysid["responses"]["speed_step_u_v"])
    t = np.arange(len(v)) * config.dt
    sim = np.asarray(simulate_first_order(sysid["speed_gain"], sysid["tau_v"], jnp.asarray(u), config.dt, v[0]))
    axes[0].step(t[:-1], u, where="post", color="0.6", label="u_v")
    axes[0].plot(t, v, label="MJX v_x")
    axes[0].plot(t, sim, "--", label=f"fit: gain {sysid['speed_gain']:.3f}, tau_v {sysid['tau_v']:.3f} s")
    axes[0].set_xlabel("t [s]")
    axes[0].set_ylabel("[m/s]")
    axes[0].legend(fontsize=8)
    for name, fits in sysid["cornering"].items():
        axes[1].plot([f["v_x"] for f in fits], [f["C_y"] for f in fits], "o-", label=name)
    a = sysid["C_y_affine"]
    vv = np.linspace(0.8, 3.2, 10)
    axes[1].plot(vv, a["c0"] + a["c1"] * vv, "k--", lw=0.8, label=f"{a['c0']:.0f} + {a['c1']:.0f} v_x")
    axes[1].set_xlabel("v_x [m/s]")
    axes[1].set_ylabel("C_y [N/rad]")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    harness.save_figure(fig, path)


def report_markdown(summary: dict) -> str:
    cfg, body = summary["config"], summary["scenarios"]
    sy = cfg["sysid"]
    st = body["circle"]["controllers"]
    metrics = ("e_perp_rms", "v_y_rms", "e_perp_max", "e_perp_rms_concrete", "e_perp_rms_grass")
    red = body["circle"]["e_perp_rms_reduction_pct_vs_pd"]
    sweep = body["speed_sweep"]["e_perp_rms_by_speed"]
    sweep_rows = []
    if sweep:
        names = list(next(iter(sweep.values())))
        sweep_rows = ["| speed [m/s] | " + " | ".join(f"{n} RMS e_perp median [m]" for n in names) + " |",
                      "|---|" + "---|" * len(names)]
        for speed, row in sweep.items():
            sweep_rows.append(f"| {speed} | " + " | ".join(f"{row[n]['median']:.4f}" for n in names) + " |")
    cyl = ["| terrain | " + " | ".join(f"{f['v_x']:.2f} m/s" for f in next(iter(sy["cornering"].values()))) + " |",
           "|---|" + "---|" * len(next(iter(sy["cornering"].values())))]
    for name, fits in sy["cornering"].items():
        cyl.append(f"| {name} | " + " | ".join(f"{f['C_y']:.0f} (r2 {f['r2']:.3f})" for f in fits) + " |")
    return "\n".join([
        "# Ackermann car (sec:experiments_traxxas) in MJX, ours beside the paper", "",
        "## System identification on concrete (and grass, for comparison)", "",
        f"Speed servo: tau_v {sy['tau_v']:.3f} s, gain {sy['speed_gain']:.3f} (r2 {sy['speed_fit']['r2']:.4f}). "
        f"Cornering stiffness C_y [N/rad] of eq:simplified_dynamics_traxxas fitted at each speed (output error):", "",
        *cyl, "",
        f"Affine on concrete: C_y = {sy['C_y_affine']['c0']:.1f} + {sy['C_y_affine']['c1']:.1f} v_x; the nominal "
        f"model uses C_y({cfg['speed']} m/s) = {cfg['C_y_nominal']:.0f} N/rad. ![sysid](sysid.png)", "",
        "## Circle", "",
        f"{summary['n_seeds']} runs per controller: a {cfg['radius_m']} m circle at {cfg['speed']} m/s for "
        f"{cfg['duration_s']} s crossing {cfg['terrains'][0]} and {cfg['terrains'][1]}; gains of "
        f"tab:control_coeffs_ackermann; DNN Phi checkpoint step {cfg['checkpoint_step']}; device "
        f"{summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        metrics_table(st, metrics=metrics), "",
        "Median RMS e_perp reduction vs nonlinear PD: " + ", ".join(f"{k} {v:.0f} %" for k, v in red.items()) + ".",
        "", f"Paper: {body['circle']['paper']}.", "",
        *analytic._ceiling_text(body["circle"], _oracle_text(body["circle"])),
        *([f"## Speed sweep ({len(body['speed_sweep']['seeds'])} runs per point)", "", *sweep_rows, ""]
          if sweep_rows else []),
        "![e_perp and v_y](trajectories.png) ![adaptation](adaptation.png)", "",
        "## What differs from the paper", "",
        "- The car is a MuJoCo model with the F1TENTH gym's 1/5-scale constants (the paper's X-Maxx constants are not "
        "given); its lateral forces come from MuJoCo's soft friction constraint, not a tyre model, so C_y grows "
        "with v_x.",
        "- Terrains differ in friction and in the friction constraint's softness (envs.mjx_scenes.TERRAINS).",
        "- The speed law is ours, as in the analytic experiment.", ""])


def _oracle_text(circle: dict) -> str:
    eta = circle.get("oracle_eta", {})
    return ("B = eta B_n per terrain with eta the identified C_y at the circle's speed over the nominal C_y ("
            + ", ".join(f"{k} {v:.3f}" for k, v in eta.items()) + ")")


def main(argv=None):
    from experiments.cli import main as cli_main

    return cli_main(["mjx_ackermann", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
