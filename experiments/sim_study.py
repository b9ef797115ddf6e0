"""The paper's simulation study (`sec:simulation`): in-distribution, night and adversarial scenarios.

World: the analytic tracked vehicle of `eq:dynamicsAB` on the 120 x 240-cell map of `experiments.train`
(4 x 6 blocks of sand / grass / ice, each block one 30 x 40 tile of its terrain's feature image, B = eta B_n),
features from the encoder (DINO ViT-S/16 if its weights are on disk, else the weight-free texture encoder)
under the left and right tracks. Phi is meta-trained by `make train` on one 150,000-step drive with random
piecewise-constant inputs. Each scenario runs 40 seeds (random start pose and random velocity reference per
seed) for every controller, one jit call per controller, with the gains of `tab:control_coeffs_sim`.

Scenarios (documented in ``SCENARIOS``):
  in_distribution: the training images and eta.
  night:           every image uniformly darkened (magic_jax.vision.terrain_images.darken), same eta.
  adversarial:     sand replaced by a look-alike "deep sand" with a much lower eta, ice replaced by an ice
                   with a changed appearance and a slightly changed eta; grass unchanged.

    python -m experiments sim_study [--seeds 40] [--set checkpoint=checkpoints/basis] [--out results/sim_study]
"""
from __future__ import annotations

import copy
import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import gains as paper_gains
from experiments import harness
from experiments import train as train_exp
from experiments.config import AdaptationChoice, Config, Gains, VelocityReferenceConfig
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary

PAPER_REDUCTION_PCT = 90.1  # in-distribution cumulative-error reduction of DNN Phi vs constant Phi

SCENARIOS = {
    "in_distribution": {"images": ["sand", "grass", "ice"], "night": False, "eta": None},
    "night": {"images": ["sand", "grass", "ice"], "night": True, "eta": None},
    # deep sand looks like sand but slips far more; the changed ice looks different and slips slightly more
    "adversarial": {"images": ["sand_lookalike", "grass", "ice_changed"], "night": False, "eta": [0.4, 1.0, 0.35]},
}
# The paper's rows, then ours (docs/choices.md, "never worse than constant Phi"): constant Phi with projection and
# the augmented and whitened DNN bases with and without projection.
CONTROLLERS = ("constant_phi", "dnn_phi", "dnn_phi_no_adapt", "dnn_phi_fixed_converged", "pd", "constant_phi_proj",
               *paper_gains.NEVER_WORSE)
# Ceilings from the simulator's truth (run on the same seeds with one-hot terrain features, `oracle_world`):
# the terrain-oracle basis with theta_0 exact, and with theta_0 = 0.
ORACLES = ("oracle_phi", "oracle_phi_theta0_zero")


@dataclasses.dataclass(frozen=True)
class SimStudyConfig(Config):
    """The simulation study: the training world, the checkpoint, runs, references, gains and scenarios."""

    world: train_exp.WorldConfig = dataclasses.field(default_factory=train_exp.WorldConfig)
    checkpoint: str = train_exp.DEFAULT_OUT
    duration_s: float = 60.0
    reference: VelocityReferenceConfig = dataclasses.field(default_factory=VelocityReferenceConfig)
    start_box: tuple = (0.0, 60.0, 0.0, 30.0)
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("sim"))  # tab:control_coeffs_sim
    # eq:adapt_law's diagonal Gamma with the Kalman sign (the typeset + sign escapes with these gains)
    adaptation: AdaptationChoice = AdaptationChoice(law="diagonal")
    scenarios: dict = dataclasses.field(default_factory=lambda: copy.deepcopy(SCENARIOS))
    controllers: tuple = CONTROLLERS
    oracles: tuple = ORACLES
    projection_rho: float = paper_gains.PROJECTION_RHO


def default_config() -> SimStudyConfig:
    return SimStudyConfig()


def scenario_world(config: dict, scenario: str):
    """(world, params, A, B, info) of one scenario: the training world with the scenario's images and eta."""
    s = config["scenarios"][scenario]
    wcfg = config["world"].replace(images=tuple(s["images"]), night=bool(s["night"]))
    if s["eta"] is not None:
        wcfg = wcfg.replace(eta=tuple(s["eta"]))
    world, params, A, B, info = train_exp.build_world(wcfg)
    params = params.replace(start_box=jnp.asarray(config["start_box"], jnp.float32))
    return world, params, A, B, info


def make_controllers(config: dict, A, B, dt, basis, info, stats=None, names=None, oracle_basis=None) -> dict:
    """The study's controllers (``config.controllers``, `experiments.gains.tracked_controllers`): theta_0 of DNN Phi
    from training, damped towards it (docs/choices.md, damping target); ``dnn_phi_no_adapt`` holds theta at
    theta_r; the never-worse rows need the basis's training ``stats``."""
    names = tuple(config["controllers"]) if names is None else tuple(names)
    return paper_gains.tracked_controllers(config["gains"], A, B, dt, config["adaptation"], names, basis, info,
                                           oracle_basis=oracle_basis, stats=stats, rho=config["projection_rho"])


def oracle_world(world, params):
    """(world, params) with each cell's features replaced by the one-hot of its terrain id: the world a
    terrain-oracle basis (`magic_jax.basis.terrain_oracle_basis`) reads the truth from. Same dynamics, starts and
    noise as ``world`` (the features enter only the controller), so its runs pair with the others seed by seed.
    At a boundary the tracks' mean mixes two one-hots while eta is read at the centre: the oracle is exact away
    from boundaries."""
    t = params.terrain
    n_terrains = int(t.eta.shape[0])
    onehot = jax.nn.one_hot(t.terrain_ids, n_terrains, dtype=jnp.float32)
    return world.with_feature_dim(n_terrains), params.replace(terrain=t.replace(features=onehot))


def basis_statistics(config: dict, basis, info, B):
    """`experiments.harness.BasisStatistics` of the checkpoint's basis on its training log."""
    log = harness.training_log(info, train_exp.default_config()["data"])
    return harness.basis_statistics(basis, log, B)


def terrain_singular_values(names: list, controllers: dict, world_params) -> dict:
    """Singular values of each learned basis (Phi as an (n m) x n_theta matrix) on every terrain: Phi at the
    terrain's mean cell feature and x = 0, for the controllers whose basis reads features."""
    t = world_params.terrain
    ids = np.asarray(t.terrain_ids)
    feats = np.asarray(t.features)
    out = {}
    for name, cp in controllers.items():
        if name not in ("dnn_phi", "dnn_phi_aug", "dnn_phi_white"):
            continue
        per = {}
        for j in range(int(t.eta.shape[0])):
            e = jnp.asarray(feats[ids == j].mean(0))
            phi = np.asarray(cp.basis(jnp.zeros(2), e))
            per[names[j] if j < len(names) else str(j)] = np.linalg.svd(phi.reshape(-1, phi.shape[-1]),
                                                                          compute_uv=False).tolist()
        out[name] = per
    return out


def reference_fn(config: dict, n_steps: int, dt: float):
    return harness.velocity_reference_fn(config["reference"], n_steps, dt)


def run_scenario(config, scenario, seeds, basis, info, verbose=True, stats_cache=None):
    """Every controller of ``config.controllers`` and every ceiling of ``config.oracles`` over ``seeds`` in one
    scenario. Returns (stats, trajectories, (world, params, info), extra) with ``extra`` the per-seed cumulative
    errors and the singular values of the learned bases per terrain."""
    from magic_jax.basis import terrain_oracle_basis
    from magic_jax.rollout import trajectory_metrics

    world, wp, A, B, winfo = scenario_world(config, scenario)
    if basis.feature_dim != world.feature_dim or basis.shape != (A.shape[0], B.shape[1], len(info["theta_r"])):
        raise ValueError(f"checkpoint basis (feature_dim {basis.feature_dim}, shape {basis.shape}) does not match the "
                         f"{scenario} world (feature_dim {world.feature_dim}, n = {A.shape[0]}, m = {B.shape[1]}); "
                         f"retrain with make train or pass the matching --checkpoint")
    n_steps = int(round(config["duration_s"] / world.dt))
    make_ref = reference_fn(config, n_steps, world.dt)
    names = tuple(config["controllers"])
    stats_cache = {} if stats_cache is None else stats_cache
    if any(n in paper_gains.NEVER_WORSE for n in names) and "stats" not in stats_cache:
        stats_cache["stats"] = basis_statistics(config, basis, info, B)
    controllers = make_controllers(config, A, B, world.dt, basis, info, stats=stats_cache.get("stats"))
    say = print if verbose else (lambda *a, **k: None)
    per_seed = {}

    def stats_fn(name, traj):   # the harness's statistics, keeping each run's cumulative error for the intervals
        m = trajectory_metrics(traj, world.dt)
        per_seed[name] = np.asarray(m["cumulative_error"])
        return harness.controller_statistics(traj, world.dt, m, seeds=seeds)

    groups, ocs = [(world, wp, controllers, "")], {}
    if config["oracles"]:
        # PD and constant Phi run with the ceiling's world (harness.constant_on_ceiling_world: the same runs bit for
        # bit), so they and the ceiling share one compiled closed loop
        ow, owp = oracle_world(world, wp)
        oracle = terrain_oracle_basis(B, owp.terrain.eta)
        ocs = make_controllers(config, A, B, world.dt, basis, info, names=config["oracles"], oracle_basis=oracle)
        moved, kept = harness.constant_on_ceiling_world(controllers, int(owp.terrain.features.shape[-1]))
        groups = [(world, wp, kept, ""), (ow, owp, {**moved, **ocs}, " (ceiling world)")]
    order = [*controllers, *ocs]
    stats, trajs = harness.evaluate_groups(groups, make_ref, seeds, n_steps, order=order, label=scenario, say=say,
                                           stats_fn=stats_fn)
    per_seed = harness.in_order(per_seed, order)
    extra = {"per_seed_cumulative_error": per_seed,
             "phi_singular_values": terrain_singular_values(list(config["scenarios"][scenario]["images"]), controllers,
                                                            wp)}
    return stats, trajs, (world, wp, winfo), extra


def sweep_target(config, scenario: str, names, cache: dict):
    """What `experiments.sweep` runs at one point of a sweep: (world, world params, {name: ControllerParams},
    make_reference, n_steps, metric_fn, randomize). ``cache`` keeps worlds (and the basis) between points that share
    them, so a gain sweep builds the world once."""
    import functools
    import json

    from magic_jax.rollout import trajectory_metrics

    if scenario not in config["scenarios"]:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {list(config['scenarios'])}")
    if "basis" not in cache:
        cache["basis"] = ensure_checkpoint(config)
    basis, info = cache["basis"]
    wkey = json.dumps([config["world"].to_dict(), config["scenarios"][scenario], list(config["start_box"])],
                      sort_keys=True, default=str)
    if wkey not in cache:
        cache[wkey] = scenario_world(config, scenario)
    world, wp, A, B, _ = cache[wkey]
    n_steps = int(round(config["duration_s"] / world.dt))
    if any(n in paper_gains.NEVER_WORSE for n in names) and "stats" not in cache:
        cache["stats"] = basis_statistics(config, basis, info, B)
    controllers = paper_gains.tracked_controllers(config["gains"], A, B, world.dt, config["adaptation"], names, basis,
                                                  info, stats=cache.get("stats"), rho=config["projection_rho"])
    return (world, wp, controllers, reference_fn(config, n_steps, world.dt), n_steps,
            functools.partial(trajectory_metrics, dt=world.dt), None)


def reduction_pct(stats: dict, metric: str = "cumulative_error", stat: str = "median") -> float:
    """(constant - dnn) / constant in percent, for the median over seeds."""
    return harness.reduction_pct(stats["constant_phi"][metric][stat], stats["dnn_phi"][metric][stat])


def ensure_checkpoint(config: dict, print_fn=print):
    """Train (make train's default run) if no checkpoint exists; return (basis, info)."""
    return harness.ensure_basis(config["checkpoint"], train_exp.default_config(), print_fn=print_fn)


def training_coverage(out_path: str, train_config: dict | None = None) -> float:
    """Re-drive the training collector (same world, inputs and key), plot its coverage; returns the fraction."""
    from experiments import sim_figures
    from magic_jax import dataset

    cfg = train_exp.default_config() if train_config is None else train_config
    world, params, A, B, _ = train_exp.build_world(cfg["world"])
    c = cfg["collector"]
    _, _, poses = dataset.collect(world, params, jax.random.key(c["seed"]), num_trajectories=c["num_trajectories"],
                                  num_steps=c["num_steps"], A=A, B=B, u_low=c["u_low"], u_high=c["u_high"],
                                  hold_s=tuple(c["hold_s"]), lpf_tau=c["lpf_tau"], return_poses=True)
    return sim_figures.coverage_figure(poses, params, out_path, title="Simulation environment and training data")


def run(seeds, config=None, out_dir="results/sim_study", figures=True, verbose=True) -> dict:
    config = SimStudyConfig.coerce(config)
    basis, info = ensure_checkpoint(config, print_fn=print if verbose else (lambda *a: None))
    scenarios, reductions, all_trajs, worlds, cache = {}, {}, {}, {}, {}
    for scenario in config["scenarios"]:
        stats, trajs, w, extra = run_scenario(config, scenario, seeds, basis, info, verbose, stats_cache=cache)
        per_seed = extra["per_seed_cumulative_error"]
        scenarios[scenario] = {
            "controllers": stats,
            "cumulative_error_reduction_pct_dnn_vs_constant": reduction_pct(stats),
            # every controller against constant Phi, with bootstrap intervals and the share of the ceiling
            "reductions_vs_constant": (harness.reductions_with_ceiling(per_seed, "constant_phi", "oracle_phi")
                                       if "constant_phi" in per_seed and len(seeds) > 1 else {}),
            "per_seed_cumulative_error": {k: v.tolist() for k, v in per_seed.items()},
            "phi_singular_values": extra["phi_singular_values"]}
        reductions[scenario] = reduction_pct(stats)
        all_trajs[scenario], worlds[scenario] = trajs, w
    cfg_out = config.to_dict()
    cfg_out["checkpoint_step"] = int(info["step"])
    cfg_out["encoder"] = worlds["in_distribution"][2] if "in_distribution" in worlds else next(iter(worlds.values()))[2]
    if "stats" in cache:
        cfg_out["basis_statistics_rows"] = cache["stats"].rows
    summary = summary_dict("sim_study", seeds, cfg_out, scenarios)
    harness.attach_sensitivity(summary, out_dir, "sensitivity")
    write_summary(out_dir, summary)
    if figures:
        from experiments import sim_figures
        summary["config"]["training_coverage_1m_squares"] = training_coverage(f"{out_dir}/environment.png")
        write_summary(out_dir, summary)
        for scenario in config["scenarios"]:
            world, wp, _ = worlds[scenario]
            shown = {k: v for k, v in all_trajs[scenario].items() if k in ("constant_phi", "dnn_phi")}
            sim_figures.scenario_figure(shown, wp, world.dt, f"{out_dir}/{scenario}.png",
                                        title=f"{scenario}: constant Phi vs DNN Phi ({len(seeds)} seeds)")
            sim_figures.adaptation_figure(all_trajs[scenario], world.dt, f"{out_dir}/{scenario}_adaptation.png",
                                          title=f"{scenario}: DNN Phi with vs without adaptation")
    atomic_write_text(f"{out_dir}/report.md", report_markdown(summary, reductions))
    if verbose:
        for scenario in config["scenarios"]:
            print(f"\n### {scenario}  (cumulative-error reduction DNN vs constant Phi: {reductions[scenario]:.1f}%)")
            print(metrics_table(scenarios[scenario]["controllers"]))
            print(harness.reductions_table(scenarios[scenario]["reductions_vs_constant"]))
    return summary


def report_markdown(summary: dict, reductions: dict) -> str:
    cfg = summary["config"]
    lines = ["# Simulation study (sec:simulation), ours beside the paper", "",
             f"{summary['n_seeds']} runs ({harness.seed_text(summary['seeds'])}; rerun with `make eval SEED_LIST=...`), {cfg['duration_s']} s "
             f"per run, device {summary['device']}, encoder {cfg['encoder']['encoder']} (feature_dim "
             f"{cfg['encoder']['feature_dim']}), checkpoint step {cfg['checkpoint_step']}. Gains of "
             f"tab:control_coeffs_sim; adaptation {cfg['adaptation']}.", "",
             "Cumulative-error reduction against constant Phi, median over seeds, with its paired bootstrap 95% "
             "interval; the ceiling is the terrain oracle (`oracle_phi`).", "",
             "| scenario | DNN Phi (paper's) | DNN Phi augmented + projection | DNN Phi whitened + projection "
             "| ceiling | paper |",
             "|---|---|---|---|---|---|"]
    paper = {"in_distribution": f"{PAPER_REDUCTION_PCT}%", "night": "DNN stays ahead (no number)",
             "adversarial": "DNN stays ahead (no number)"}

    def cell(red, name):
        r = red.get(name, {}).get("median")
        return "-" if r is None else f"{r['value']:.1f}% [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}]"

    for s, r in reductions.items():
        red = summary["scenarios"][s].get("reductions_vs_constant") or {}
        first = cell(red, "dnn_phi") if red else f"{r:.1f}%"
        lines.append(f"| {s} | {first} | {cell(red, 'dnn_phi_aug_proj')} | {cell(red, 'dnn_phi_white_proj')} | "
                     f"{cell(red, 'oracle_phi')} | {paper.get(s, '')} |")
    lines.append("")
    for s, body in summary["scenarios"].items():
        lines += [f"## {s}", "", metrics_table(body["controllers"]), ""]
        if body.get("reductions_vs_constant"):
            lines += ["Cumulative-error reduction against constant Phi, with paired bootstrap 95% intervals over "
                      "seeds (4,000 resamples); the ceiling is `oracle_phi` (the true eta per terrain, theta_0 "
                      "exact):", "", harness.reductions_table(body["reductions_vs_constant"]), ""]
        sv = body.get("phi_singular_values", {})
        if sv:
            lines += ["Singular values of each learned basis on every terrain (Phi as an (n m) x n_theta matrix at "
                      "the terrain's mean feature, x = 0):", ""]
            for name, per in sv.items():
                lines.append(f"- {name}: " + "; ".join(f"{t} {', '.join(f'{x:.3g}' for x in v)}"
                                                        for t, v in per.items()))
            lines.append("")
    lines += harness.sensitivity_lines(summary, "sensitivity", "make sensitivity")
    lines += ["## Controllers that are not in the paper", "",
              "- `oracle_phi`, `oracle_phi_theta0_zero`: the ceiling. The terrain-oracle basis (true eta per terrain, "
              "read from one-hot terrain features), with theta_0 exact and with theta_0 = 0, same law and gains.",
              "- `constant_phi_proj`: constant Phi with the control-matrix projection (below).",
              "- `dnn_phi_aug`: the augmented basis [Phi_dnn, Phi_const], theta_0 = [theta_converged, 0].",
              "- `dnn_phi_white`: the DNN basis in whitened theta coordinates (the regressor's directions carry equal "
              "information over the training log).",
              "- `_proj`: the control-matrix projection: at every step theta_hat is projected, in the metric of "
              f"Gamma^-1, onto ||B_n^-1 Phi(x, E) theta||_F <= rho = {cfg.get('projection_rho')}, so sigma_min(B_hat) "
              ">= (1 - rho) sigma_min(B_n) (docs/choices.md).",
              "",
              "## What differs from the paper and why", "",
              "- Terrain images are procedural (no photographs can be shipped); features come from the "
              "weight-free texture encoder unless DINO weights are on disk.",
              "- The paper does not give eta per terrain, vehicle constants, map scale, reference statistics or "
              "run duration; ours are in the config above and were not tuned towards the paper's number.",
              "- eq:adapt_law is run with the Kalman sign of the Gamma update: the typeset + sign escapes in "
              "finite time with these gains (tests/test_adaptation.py).", ""]
    return "\n".join(lines)


def main(argv=None):
    """``python -m experiments.sim_study ...`` is ``python -m experiments sim_study ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["sim_study", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
