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
CONTROLLERS = ("constant_phi", "dnn_phi", "dnn_phi_no_adapt", "dnn_phi_fixed_converged", "pd")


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


def make_controllers(config: dict, A, B, dt, basis, info) -> dict:
    """The study's controllers (``CONTROLLERS``, `experiments.gains.tracked_controllers`): theta_0 of DNN Phi from
    training, damped towards it (docs/choices.md, damping target); ``dnn_phi_no_adapt`` holds theta at theta_r."""
    return paper_gains.tracked_controllers(config["gains"], A, B, dt, config["adaptation"], CONTROLLERS, basis, info)


def reference_fn(config: dict, n_steps: int, dt: float):
    return harness.velocity_reference_fn(config["reference"], n_steps, dt)


def run_scenario(config, scenario, seeds, basis, info, verbose=True):
    world, wp, A, B, winfo = scenario_world(config, scenario)
    if basis.feature_dim != world.feature_dim or basis.shape != (A.shape[0], B.shape[1], len(info["theta_r"])):
        raise ValueError(f"checkpoint basis (feature_dim {basis.feature_dim}, shape {basis.shape}) does not match the "
                         f"{scenario} world (feature_dim {world.feature_dim}, n = {A.shape[0]}, m = {B.shape[1]}); "
                         f"retrain with make train or pass the matching --checkpoint")
    n_steps = int(round(config["duration_s"] / world.dt))
    make_ref = reference_fn(config, n_steps, world.dt)
    controllers = make_controllers(config, A, B, world.dt, basis, info)
    stats, trajs = harness.evaluate(world, wp, controllers, make_ref, seeds, n_steps, label=scenario,
                                    say=print if verbose else (lambda *a, **k: None))
    return stats, trajs, (world, wp, winfo)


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
    controllers = paper_gains.tracked_controllers(config["gains"], A, B, world.dt, config["adaptation"], names, basis,
                                                  info)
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
    scenarios, reductions, all_trajs, worlds = {}, {}, {}, {}
    for scenario in config["scenarios"]:
        stats, trajs, w = run_scenario(config, scenario, seeds, basis, info, verbose)
        scenarios[scenario] = {"controllers": stats,
                               "cumulative_error_reduction_pct_dnn_vs_constant": reduction_pct(stats)}
        reductions[scenario] = reduction_pct(stats)
        all_trajs[scenario], worlds[scenario] = trajs, w
    cfg_out = config.to_dict()
    cfg_out["checkpoint_step"] = int(info["step"])
    cfg_out["encoder"] = worlds["in_distribution"][2]
    summary = summary_dict("sim_study", seeds, cfg_out, scenarios)
    write_summary(out_dir, summary)
    if figures:
        from experiments import sim_figures
        summary["config"]["training_coverage_1m_squares"] = training_coverage(f"{out_dir}/environment.png")
        write_summary(out_dir, summary)
        for scenario in config["scenarios"]:
            world, wp, _ = worlds[scenario]
            sim_figures.scenario_figure(all_trajs[scenario], wp, world.dt, f"{out_dir}/{scenario}.png",
                                        title=f"{scenario}: constant Phi vs DNN Phi ({len(seeds)} seeds)")
            sim_figures.adaptation_figure(all_trajs[scenario], world.dt, f"{out_dir}/{scenario}_adaptation.png",
                                          title=f"{scenario}: DNN Phi with vs without adaptation")
    atomic_write_text(f"{out_dir}/report.md", report_markdown(summary, reductions))
    if verbose:
        for scenario in config["scenarios"]:
            print(f"\n### {scenario}  (cumulative-error reduction DNN vs constant Phi: {reductions[scenario]:.1f}%)")
            print(metrics_table(scenarios[scenario]["controllers"]))
    return summary


def report_markdown(summary: dict, reductions: dict) -> str:
    cfg = summary["config"]
    lines = ["# Simulation study (sec:simulation), ours beside the paper", "",
             f"{summary['n_seeds']} seeds, {cfg['duration_s']} s per run, device {summary['device']}, encoder "
             f"{cfg['encoder']['encoder']} (feature_dim {cfg['encoder']['feature_dim']}), checkpoint step "
             f"{cfg['checkpoint_step']}. Gains of tab:control_coeffs_sim; adaptation {cfg['adaptation']}.", "",
             "| scenario | cumulative-error reduction, DNN Phi vs constant Phi (median over seeds) | paper |",
             "|---|---|---|"]
    paper = {"in_distribution": f"{PAPER_REDUCTION_PCT}%", "night": "DNN stays ahead (no number)",
             "adversarial": "DNN stays ahead (no number)"}
    for s, r in reductions.items():
        lines.append(f"| {s} | {r:.1f}% | {paper.get(s, '')} |")
    lines.append("")
    for s, body in summary["scenarios"].items():
        lines += [f"## {s}", "", metrics_table(body["controllers"]), ""]
    lines += ["## What differs from the paper and why", "",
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
