"""40-seed baseline on the analytic tracked model: PD vs constant Phi with and without adaptation.

Scenario (documented config, see ``default_config``): the analytic tracked vehicle of `eq:dynamicsAB` on a
120 x 240-cell map (0.25 m cells, 30 m x 60 m) of 4 x 6 blocks of sand / grass / ice laid out as
(row + col) mod 3, each scaling B_n by its eta; random piecewise-constant velocity references (new value
every 2-6 s, smoothed by two 0.5 s first-order filters), 60 s per run, random start pose per seed; gains of
`tab:control_coeffs_sim`. The terrain-oracle basis (features = one-hot terrain id) stands in for a
perfectly trained DNN Phi until the meta-learned one exists.

    python -m experiments.tracked_baseline --seeds 40 --out results/tracked_baseline
"""
from __future__ import annotations

import dataclasses
import sys

import jax.numpy as jnp

from envs.terrain import TerrainMap, block_layout, one_hot_features
from envs.tracked_analytic import TrackedAnalyticWorld
from experiments import gains as paper_gains
from experiments import harness
from experiments.config import AdaptationChoice, BlockMapConfig, Gains, VelocityReferenceConfig
from magic_jax.basis import terrain_oracle_basis
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.vehicle import nominal_matrices


CONTROLLERS = ("pd", "constant_phi_no_adapt", "constant_phi_diag", "constant_phi_full", "oracle_phi_no_adapt",
               "oracle_phi_full")


@dataclasses.dataclass(frozen=True)
class BaselineConfig(BlockMapConfig):
    """The analytic tracked vehicle on the block map (`experiments.config.BlockMapConfig`) with one-hot
    features, and its runs."""

    duration_s: float = 60.0
    reference: VelocityReferenceConfig = dataclasses.field(default_factory=VelocityReferenceConfig)
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("sim"))   # tab:control_coeffs_sim
    adaptation: AdaptationChoice = AdaptationChoice()


def default_config() -> BaselineConfig:
    return BaselineConfig()


def build(config: BaselineConfig):
    world = TrackedAnalyticWorld(dt=config["dt"])
    ids = block_layout(tuple(config["map_shape"]), tuple(config["blocks"]), len(config["terrains"]))
    terrain = TerrainMap(terrain_ids=ids, features=one_hot_features(ids, len(config["terrains"])),
                         eta=jnp.asarray(config["eta"], jnp.float32), cell_size=jnp.asarray(config["cell_size_m"]),
                         origin=jnp.zeros(2))
    wp = world.default_params(terrain=terrain, vehicle=config["vehicle"])
    wp = wp.replace(start_box=jnp.asarray(config["start_box"], jnp.float32))
    A, B = nominal_matrices(wp.vehicle)
    oracle = terrain_oracle_basis(B, jnp.asarray(config["eta"]))
    controllers = paper_gains.tracked_controllers(config["gains"], A, B, config["dt"], config["adaptation"],
                                                  CONTROLLERS, oracle_basis=oracle)
    n_steps = int(round(config["duration_s"] / config["dt"]))
    return world, wp, controllers, harness.velocity_reference_fn(config["reference"], n_steps, config["dt"]), n_steps


def run(seeds, config=None, out_dir="results/tracked_baseline", verbose=True) -> dict:
    config = BaselineConfig.coerce(config)
    world, wp, controllers, make_reference, n_steps = build(config)
    # the world's features are the one-hot terrain ids, so constant Phi runs in the oracle basis's form (the same runs
    # bit for bit: harness.constant_on_ceiling_world) and shares the oracle's compiled closed loop
    moved, _ = harness.constant_on_ceiling_world(controllers, int(wp.terrain.features.shape[-1]))
    results, _ = harness.evaluate(world, wp, {n: moved.get(n, cp) for n, cp in controllers.items()}, make_reference,
                                  seeds, n_steps, label="block_terrain",
                                  say=print if verbose else (lambda *a, **k: None), keep=False)
    plain = config.to_dict()
    summary = summary_dict("tracked_baseline", seeds, plain, {"block_terrain": {"controllers": results}})
    write_summary(out_dir, summary)
    table = metrics_table(results)
    report = ["# Analytic tracked vehicle: PD vs constant Phi (40-seed baseline)", "",
              f"Seeds: {len(seeds)}; {config['duration_s']} s per run; terrains {plain['terrains']} with eta "
              f"{plain['eta']}; gains of tab:control_coeffs_sim; adaptation sign {config['adaptation']['gamma_sign']}"
              f" ({config['adaptation']['discretisation']} discretisation).", "",
              "`pd` and `constant_phi_no_adapt` are the same controller by construction (theta = 0).", "",
              table, ""]
    atomic_write_text(f"{out_dir}/report.md", "\n".join(report))
    if verbose:
        print(table)
    return summary


def main(argv=None):
    """``python -m experiments.tracked_baseline ...`` is ``python -m experiments tracked_baseline ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["tracked_baseline", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
