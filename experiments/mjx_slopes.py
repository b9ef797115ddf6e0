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

    python -m experiments mjx_slopes [--seeds 40 | --seed-list 3,5] [--set a.b=value] [--out DIR]
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

from envs import mjx_randomization as R
from envs.mjx_scenes import TERRAINS
from experiments import gains as paper_gains
from experiments import harness, mjx_common
from experiments.config import AdaptationChoice, Config, Gains
from magic_jax.meta_learning import TrainConfig
from magic_jax.reference import PositionReference, line_trajectory
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.vision.encoders import default_encoder

PAPER_RMSE = {"constant_phi": (0.130, 0.038), "dnn_phi": (0.061, 0.022)}   # tab:tracking_error_mars_yard
PAPER_IMPROVEMENT_PCT = 53.0
CONTROLLERS = ("constant_phi", "dnn_phi")   # the paper's rows
# ours (docs/choices.md, "never worse than constant Phi"), run beside the paper's by default
EXTRA_CONTROLLERS = ("constant_phi_proj", *paper_gains.NEVER_WORSE)
# the ceiling: a basis that knows the terrain, with B fitted per terrain from logged runs (theta_0 exact, and 0)
ORACLES = ("oracle_phi", "oracle_phi_theta0_zero")


@dataclasses.dataclass(frozen=True)
class SceneConfig(Config):
    """The slopes scene (`envs.mjx_scenes.slopes_scene`); ``images``: one image per terrain (a generator name or
    a .png/.jpg file) in place of the terrains' own looks."""

    cross_slope_deg: float = 12.0
    grades_deg: tuple = (0.0, 5.0)
    lengths: tuple = (6.0, 6.0)
    terrain_names: tuple = ("flagstone", "gravel")
    images: tuple | None = None


@dataclasses.dataclass(frozen=True)
class SlopesDataConfig(Config):
    """The training log: random-waypoint drives on the slopes (`experiments.mjx_common.waypoint_drives`)."""

    path: str = "data/mjx_slopes/slopes_drive_randomised_camera_tilt.npz"
    num_drives: int = 4
    drive_s: float = 300.0
    seed: int = 0
    region: tuple = (0.5, 11.5, -2.5, 2.5)
    speed_range: tuple = (0.1, 0.6)
    perturb_std: tuple = (0.1, 0.3)
    perturb_hold_s: tuple = (0.5, 2.0)
    u_max: tuple = (1.0, 2.0)
    lpf_tau: float = 0.0
    # each drive under the evaluation's randomisation (its own keys, from ``seed``): the same ranges, the camera and
    # the slope angle included (issue 17: the logs are collected under the same randomisation)
    randomization: mjx_common.RandomizationConfig = dataclasses.field(
        default_factory=lambda: mjx_common.TRAIN_RANDOMIZATION)


@dataclasses.dataclass(frozen=True)
class SlopesEvalConfig(Config):
    """The evaluation: a straight line across both slopes, start pose noise, friction jitter per terrain and the
    per-seed randomisation of `envs.mjx_randomization` (``randomization``; its ``off()`` gives the runs without)."""

    start: tuple = (-1.0, 0.0)
    end_x: float = 12.5
    speed: float = 0.4
    dt: float = mjx_common.TRAIN_DT    # [s] control period (the paper's 20 Hz; the training drives keep theirs)
    init_noise: tuple = (0.05, 0.05, 0.03)
    friction_jitter: tuple = (0.05, 0.10)
    randomization: mjx_common.RandomizationConfig = dataclasses.field(
        default_factory=lambda: mjx_common.EVAL_RANDOMIZATION)


@dataclasses.dataclass(frozen=True)
class SlopesConfig(Config):
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    sysid_dir: str = "results/sysid"
    data: SlopesDataConfig = dataclasses.field(default_factory=SlopesDataConfig)
    checkpoint: str = "checkpoints/mjx_slopes_randomised_camera_tilt"
    train_results: str = "results/mjx_slopes/train"
    train: TrainConfig = TrainConfig(steps=2000)   # tab:hyperparameters; steps: ours (CPU budget)
    eval: SlopesEvalConfig = dataclasses.field(default_factory=SlopesEvalConfig)
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("slopes"))  # tab:control_coeffs_slopes
    # No controller-side clip of (u_v, u_omega): the paper gives none, and the vehicle limits itself (the
    # MJCF's track-speed ctrlrange and torque forcerange, like the GVR-Bot's internal speed controller).
    # A box here, e.g. [[-1, -3], [1, 3]], is a user choice; `experiments.mjx_degradation` reports it too.
    u_limits: tuple | None = None
    adaptation: AdaptationChoice = AdaptationChoice(law="diagonal")
    controllers: tuple = CONTROLLERS + EXTRA_CONTROLLERS
    oracles: tuple = ORACLES
    projection_rho: float = paper_gains.PROJECTION_RHO


def default_config() -> SlopesConfig:
    return SlopesConfig()


SWEEP_LEVELS = ("pose_noise_std", "vel_noise_std", "cmd_noise_std")   # per-step levels: params leaves, not draws


def _sweep_ranges(config: SlopesConfig):
    """(randomisation config with the per-step noise levels zero, {level name: array}) of ``config.eval``."""
    r = mjx_common.RandomizationConfig.coerce(config["eval"]["randomization"])
    r = r.off() if not r.enabled else r
    levels = {}
    for k in SWEEP_LEVELS:
        v = getattr(r, k)
        n = R.RANGE_SHAPES[k][0]
        try:
            a = np.asarray(v, np.float32)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (n,):
            raise ValueError(f"eval.randomization.{k} must be a list of {n} numbers, got {v!r}")
        levels[k] = jnp.asarray(a)
    return r.replace(**{k: (0.0,) * R.RANGE_SHAPES[k][0] for k in SWEEP_LEVELS}), levels


def sweep_randomization(config, base_config, world):
    """(randomiser, ranges, noise levels) of one sweep point: the randomiser of ``base_config`` (which ranges are
    drawn, the blur kernel's radius, the field cells and fault phase: what the compiled loop depends on), the ranges
    of ``config`` (leaves of the world's params, so they can differ between points) and its per-step noise levels
    (written into the params directly, so they can be swept from zero). ValueError, naming the entry, where the
    point needs another compiled loop: a range nonzero here but zero in the base config, a larger blur_sigma_max,
    another field_cells or fault_phase."""
    r_pt, levels = _sweep_ranges(config)
    r_base, _ = _sweep_ranges(base_config)
    randomize, _ = mjx_common.randomization(base_config["eval"]["friction_jitter"], r_base, world)
    try:
        own, ranges = mjx_common.randomization(config["eval"]["friction_jitter"], r_pt, world)
    except ValueError as e:
        raise ValueError(f"eval.randomization: {e}") from None
    for k in ("field_cells", "fault_phase"):
        if getattr(own, k) != getattr(randomize, k):
            raise ValueError(f"eval.randomization.{k} shapes the compiled loop and cannot differ from the sweep's base "
                             f"config ({getattr(randomize, k)!r}); set it in `fixed`")
    missing = randomize.not_drawn(ranges)
    if missing:
        blur = [n for n in missing if n == "blur_sigma_max" and n in randomize.draws]
        off = [n for n in missing if n not in blur]
        msg = []
        if off:
            msg.append(", ".join(f"eval.randomization.{n}" for n in off) + " is nonzero at this point but zero in the "
                       "sweep's base config, so its draw is not in the compiled loop: set it nonzero in `fixed` (or "
                       "the base config); its values (0 included) can then be swept")
        if blur:
            msg.append(f"eval.randomization.blur_sigma_max exceeds the base config's "
                       f"({r_base.blur_sigma_max:g} px), which sets the blur kernel's radius: set the largest value "
                       f"swept in `fixed`")
        raise ValueError("; ".join(msg))
    return randomize, ranges, levels


def sweep_target(config, scenario: str, names, cache: dict):
    """What `experiments.sweep` runs at one point (see `experiments.sim_study.sweep_target`); scenario "slopes".

    Every range of ``eval.randomization`` and the per-terrain ``eval.friction_jitter`` are leaves of the world's
    params (`envs.mjx_randomization.RandomizationRanges`), so a sweep varies them in one compiled loop, e.g.
    ``axes={"eval.randomization.pose_bias_max": [[0, 0, 0], [0.01, 0.01, 0.005]]}`` or
    ``eval.randomization.ref_delay_max``. Which of them are drawn at all is static and comes from the sweep's base
    config (the defaults with the sweep's ``fixed``: ``cache["sweep_base_config"]``, else this point's config;
    `sweep_randomization`). The per-step noise levels (pose jitter, velocity and command noise) are written into the
    world's params rather than drawn by the randomiser, so they can be swept from zero too (e.g. the ranking
    against the sensor noise level)."""
    import functools
    import json

    from magic_jax.rollout import trajectory_metrics

    config = SlopesConfig.coerce(config)
    base_config = SlopesConfig.coerce(cache.get("sweep_base_config", config))
    if scenario != "slopes":
        raise ValueError(f"unknown scenario {scenario!r} for mjx_slopes; expected 'slopes'")
    wkey = json.dumps(["world", config.scene.to_dict(), config.eval.dt], default=str)
    if wkey not in cache:
        cache[wkey] = mjx_common.slopes_world(config["scene"], config.eval.dt)
    world, base = cache[wkey]
    # the point's randomisation is checked before the nominal model and the basis (which may identify or train)
    randomize, ranges, levels = sweep_randomization(config, base_config, world)
    nkey = json.dumps(["nominal", config.sysid_dir])
    if nkey not in cache:
        cache[nkey] = mjx_common.nominal_model(config["sysid_dir"])
    A, B, _ = cache[nkey]
    if "basis" not in cache:
        cache["basis"] = mjx_common.slopes_basis(config)
    basis, info = cache["basis"]
    e = config["eval"]
    duration = (e["end_x"] - e["start"][0]) / e["speed"]
    n_steps = int(round(duration / world.dt))
    reference = PositionReference(trajectory=line_trajectory(jnp.asarray(e["start"], jnp.float32), 0.0, e["speed"]),
                                  gains=mjx_common.position_gains(config["gains"]))
    params = mjx_common.seed_params(base, [e["start"][0], e["start"][1], 0.0], e["init_noise"]).replace(
        randomization=ranges, **levels)
    if any(n in paper_gains.NEVER_WORSE for n in names) and "stats" not in cache:
        cache["stats"] = mjx_common.basis_statistics(config, basis, info, B)
    controllers = mjx_common.controllers(config, A, B, world.dt, names, basis, info, stats=cache.get("stats"))
    return (world, params, controllers, harness.fixed_reference(reference), n_steps,
            functools.partial(trajectory_metrics, dt=world.dt), randomize)


def run(seeds, config=None, out_dir="results/mjx_slopes", figures=True, verbose=True) -> dict:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    config = SlopesConfig.coerce(config)
    mjx_common.input_limits(config["u_limits"])   # a bad u_limits fails here, not after the training
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world, base = mjx_common.slopes_world(config["scene"], config["eval"]["dt"])
    A, B, vp = mjx_common.nominal_model(config["sysid_dir"])
    basis, info = mjx_common.slopes_basis(config, print_fn=lambda s: say(s, flush=True))
    e = config["eval"]
    duration = (e["end_x"] - e["start"][0]) / e["speed"]
    n_steps = int(round(duration / world.dt))
    reference = PositionReference(trajectory=line_trajectory(jnp.asarray(e["start"], jnp.float32), 0.0, e["speed"]),
                                  gains=mjx_common.position_gains(config["gains"]))
    params = mjx_common.seed_params(base, [e["start"][0], e["start"][1], 0.0], e["init_noise"])
    names = tuple(config["controllers"])
    if not set(CONTROLLERS) <= set(names):
        raise ValueError(f"controllers must include the paper's {list(CONTROLLERS)}; got {list(names)}")
    stats_b = (mjx_common.basis_statistics(config, basis, info, B)
               if any(n in paper_gains.NEVER_WORSE for n in names) else None)
    controllers = mjx_common.controllers(config, A, B, world.dt, names, basis, info, stats=stats_b)
    t_cross = (config["scene"]["lengths"][0] - e["start"][0]) / e["speed"]
    k_cross, k5 = int(round(t_cross / world.dt)), int(round(5.0 / world.dt))
    segments = {"flagstone": slice(0, k_cross), "gravel_first_5s": slice(k_cross, k_cross + k5),
                "last_5s": slice(n_steps - k5, n_steps)}

    def stats_fn(name, traj):
        out = mjx_common.mjx_statistics(traj, world.dt, B=B, world=world)
        err2 = np.sum((traj.pose[..., :2] - traj.p_d) ** 2, axis=-1)
        out["segment_rmse"] = {k: float(np.sqrt(err2[:, sl].mean(1)).mean()) for k, sl in segments.items()}
        return out

    randomize, ranges = mjx_common.randomization(e["friction_jitter"], e["randomization"], world)
    params = params.replace(randomization=ranges)
    make_ref = harness.fixed_reference(reference)
    stats, trajs = harness.evaluate(world, params, controllers, make_ref, seeds, n_steps, randomize=randomize,
                                    stats_fn=stats_fn, label="slopes", say=say, metric="position_rmse")
    oracle_fit = None
    if config["oracles"]:
        ow, obase, oracle, C = mjx_common.fitted_oracle_basis(config, world, A, B, print_fn=lambda s: say(s, flush=True))
        ocs = mjx_common.controllers(config, A, B, world.dt, tuple(config["oracles"]), oracle_basis=oracle)
        # the same draws, less the camera (the oracle's features are the terrain itself)
        orand, oranges = mjx_common.randomization(e["friction_jitter"], mjx_common.without_camera(e["randomization"]),
                                                  ow)
        oparams = mjx_common.seed_params(obase, [e["start"][0], e["start"][1], 0.0], e["init_noise"]).replace(
            randomization=oranges)
        ostats, otrajs = harness.evaluate(ow, oparams, ocs, harness.fixed_reference(reference), seeds,
                                          n_steps, randomize=orand, stats_fn=stats_fn, label="slopes (ceiling)",
                                          say=say, metric="position_rmse")
        stats.update(ostats)
        trajs.update(otrajs)
        names_t = list(config["scene"]["terrain_names"])
        oracle_fit = {names_t[j]: {"dB": np.asarray(C[j]).tolist(),
                                   "B_singular_values": np.linalg.svd(np.asarray(B) + np.asarray(C[j]),
                                                                      compute_uv=False).tolist()}
                      for j in range(len(names_t))}
    c, d = (stats[k]["position_rmse"]["mean"] for k in ("constant_phi", "dnn_phi"))
    improvement = 100.0 * (c - d) / c
    cfg_out = dict(config.to_dict(), sysid={"k1": vp.k1, "tau_v": vp.tau_v, "k2": vp.k2, "tau_omega": vp.tau_omega},
                   checkpoint_step=int(info["step"]), duration_s=duration, n_steps=n_steps,
                   theta_converged=np.asarray(info["theta_converged"]).tolist(),
                   encoder={"encoder": type(default_encoder()).__name__, "feature_dim": int(world.feature_dim)})
    per_run = {k: stats[k]["position_rmse_per_run"] for k in stats}
    boot = {stat: mjx_common.bootstrap_reduction(per_run["constant_phi"], per_run["dnn_phi"], fn)
            for stat, fn in (("mean", np.mean), ("median", np.median))} if len(seeds) > 1 else {}
    reductions = harness.reductions_with_ceiling(per_run, "constant_phi", "oracle_phi") if len(seeds) > 1 else {}
    scenarios = {"slopes": {"controllers": stats, "position_rmse_improvement_pct_dnn_vs_constant": improvement,
                            "improvement_bootstrap_95": boot,
                            "reductions_vs_constant": reductions, "oracle_fit": oracle_fit,
                            "paper": {"position_rmse_mean_std": PAPER_RMSE, "improvement_pct": PAPER_IMPROVEMENT_PCT}}}
    summary = summary_dict("mjx_slopes", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    harness.attach_sensitivity(summary, out_dir, "sensitivity_mjx_slopes")
    write_summary(out_dir, summary)
    if figures:
        shown = {k: v for k, v in trajs.items() if k in CONTROLLERS}
        harness.tracking_error_figure(shown, world.dt, os.path.join(out_dir, "tracking_error.png"),
                              f"MJX slopes: {len(seeds)} runs per controller", marks={"flagstone -> gravel": t_cross})
        mjx_common.spread_figure(shown, world.dt, os.path.join(out_dir, "spread.png"),
                                 f"MJX slopes: every run ({len(seeds)} per controller) and per-run RMSE")
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary, improvement))
    say(metrics_table(stats, metrics=("position_rmse", "velocity_rmse")))
    if reductions:
        say(harness.reductions_table(reductions))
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
    boot = body.get("improvement_bootstrap_95") or {}
    ci = lambda k: (f" (95 % bootstrap {boot[k]['ci95'][0]:.0f} to {boot[k]['ci95'][1]:.0f} %)"  # noqa: E731
                    if k in boot else "")
    rows.append(f"| improvement of DNN Phi over constant Phi | {improvement:.0f} %{ci('mean')} | "
                f"{boot['median']['value']:.0f} %{ci('median')} | {PAPER_IMPROVEMENT_PCT:.0f} % |" if boot else
                f"| improvement of DNN Phi over constant Phi | {improvement:.0f} % | | {PAPER_IMPROVEMENT_PCT:.0f} % |")
    sy = cfg["sysid"]
    return "\n".join([
        "# Slopes (sec:experiments_mars_slopes_JPL) in MuJoCo/MJX, ours beside the paper", "",
        f"{summary['n_seeds']} runs per controller ({harness.seed_text(summary['seeds'])}; rerun with `make eval-mjx "
        f"SEED_LIST=...`; paper: 5), straight line across flagstone then gravel, "
        f"{cfg['duration_s']:.1f} s at {cfg['eval']['speed']} m/s; gains of tab:control_coeffs_slopes; "
        f"A_n, B_n from system identification on flat concrete (k1 {sy['k1']:.3f}, tau_v {sy['tau_v']:.3f} s, "
        f"k2 {sy['k2']:.3f}, tau_omega {sy['tau_omega']:.3f} s); DNN Phi trained on 20 min of logged slope driving "
        f"(checkpoint step {cfg['checkpoint_step']}); device {summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        *rows, "",
        "![tracking error](tracking_error.png) ![spread](spread.png)", "",
        metrics_table(st, metrics=("position_rmse", "velocity_rmse")), "",
        *_never_worse_text(summary),
        *harness.sensitivity_lines(summary, "sensitivity_mjx_slopes",
                                   "python -m experiments sensitivity --set target=mjx_slopes"),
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
        f"- {summary['n_seeds']} simulated runs instead of 5 hardware runs. Runs differ by start pose, friction "
        "jitter per terrain, and the per-seed randomisation of envs.mjx_randomization "
        f"({_randomization_text(cfg['eval']['randomization'])}); the training drives are randomised as "
        f"{_randomization_text(cfg['data']['randomization'])}. "
        "The RMSE is of the measured pose, as on hardware.",
        f"- Input limits: {cfg['u_limits'] or 'none on the controller side'}; u was clipped by the controller in "
        + ", ".join(f"{st[n]['saturated_steps']}" for n in ('constant_phi', 'dnn_phi')) + " steps (constant / DNN), "
        "and a track speed sent to the servos exceeded their ctrlrange in "
        + ", ".join(f"{st[n]['track_limit_steps']}" for n in ('constant_phi', 'dnn_phi')) + " steps.",
        f"- Features come from the project's default encoder ({cfg['encoder']['encoder']}, feature_dim "
        f"{cfg['encoder']['feature_dim']}) on procedural images.",
        "- The training log is a random-waypoint driver, not tele-operation; the training step count is ours.", ""])


def _never_worse_text(summary: dict) -> list:
    """The report's section on the rows that are not in the paper: reductions with intervals and the ceiling."""
    body = summary["scenarios"]["slopes"]
    red = body.get("reductions_vs_constant") or {}
    if not red:
        return []
    st = body["controllers"]
    lines = ["## Ceiling and the controllers that are not in the paper", "",
             "Position-RMSE reduction against constant Phi over the runs, paired bootstrap 95 % intervals (4,000 "
             "resamples of the runs). `oracle_phi` is the ceiling: a basis that knows the terrain under the robot "
             "(one-hot features), with one control-matrix error per terrain fitted by least squares on the training "
             "drives repeated on that world, theta_0 exact (`oracle_phi_theta0_zero`: theta_0 = 0). "
             "`constant_phi_proj`, `dnn_phi_aug` ([Phi_dnn, Phi_const]), `dnn_phi_white` (whitened theta "
             "coordinates) and the `_proj` rows (the control-matrix projection: B_hat kept away from singular at every step) are ours "
             "(docs/choices.md).", "", harness.reductions_table(red), ""]
    fit = body.get("oracle_fit") or {}
    for t, f in fit.items():
        lines.append(f"- fitted B_n + dB on {t}: singular values {', '.join(f'{x:.3f}' for x in f['B_singular_values'])}")
    worst = {k: max(v["position_rmse_per_run"]) for k, v in st.items()}
    lines += ["", "Worst run's position RMSE per controller: " + ", ".join(f"{k} {v:.3f} m" for k, v in worst.items()),
              "", "Phi's singular values (as an (n m) x n_theta matrix, median over runs and steps): " + "; ".join(
                  f"{k} {', '.join(f'{x:.3g}' for x in v['phi_singular_values_median'])}" for k, v in st.items()
                  if k.startswith("dnn_phi")), ""]
    return lines


def _randomization_text(r: dict) -> str:
    if not r.get("enabled", True) or not any(v for k, v in r.items() if k not in ("field_cells", "enabled")):
        return "all ranges zero"
    return (f"friction / softness / resistance fields +-{r['friction_field_std']:g} / {r['shear_field_std']:g} / "
            f"{r['resistance_field_std']:g} (std, {r['field_cells']:g}-cell correlation), pose offset up to "
            f"{list(r['pose_bias_max'])} and jitter {list(r['pose_noise_std'])}, velocity noise {list(r['vel_noise_std'])} and bias up to "
            f"{list(r['vel_bias_max'])}, servo gain +-{r['servo_gain_range']:g}, command delay up to "
            f"{r['cmd_delay_max']:g} s and noise {list(r['cmd_noise_std'])}"
            + (f", fault factor +-{r['fault_factor_range']:g}, period +-{r['fault_period_range']:g} s"
               + (", random phase" if r["fault_phase"] else "") if r["fault_factor_range"] or r["fault_phase"] else "")
            + mjx_common.randomization_text_added(r))


def main(argv=None):
    """``python -m experiments.mjx_slopes ...`` is ``python -m experiments mjx_slopes ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["mjx_slopes", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
