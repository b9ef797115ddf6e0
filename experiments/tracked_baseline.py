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

import sys

import jax.numpy as jnp

from envs.terrain import TerrainMap, block_layout, one_hot_features
from envs.tracked_analytic import TrackedAnalyticWorld
from experiments import gains as paper_gains
from experiments import harness
from magic_jax.basis import terrain_oracle_basis
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.vehicle import VehicleParams, nominal_matrices


CONTROLLERS = ("pd", "constant_phi_no_adapt", "constant_phi_diag", "constant_phi_full", "oracle_phi_no_adapt",
               "oracle_phi_full")


def default_config() -> dict:
    return {
        "dt": 0.05, "duration_s": 60.0, "map_shape": [120, 240], "blocks": [4, 6], "cell_size_m": 0.25,
        "terrains": ["sand", "grass", "ice"], "eta": [0.7, 1.0, 0.4],
        "vehicle": {"tau_v": 0.5, "tau_omega": 0.3, "k1": 1.0, "k2": 1.0, "x_icr": 0.0},
        "start_box": [10.0, 50.0, 5.0, 25.0],
        "reference": {"v_range": [0.0, 1.0], "omega_range": [-0.5, 0.5], "segment_range_s": [2.0, 6.0],
                      "tau_smooth_s": 0.5},
        "gains": paper_gains.table("sim"),   # tab:control_coeffs_sim
        "adaptation": {"gamma_sign": -1, "discretisation": "exact"},
    }


def build(config: dict):
    world = TrackedAnalyticWorld(dt=config["dt"])
    ids = block_layout(tuple(config["map_shape"]), tuple(config["blocks"]), len(config["terrains"]))
    terrain = TerrainMap(terrain_ids=ids, features=one_hot_features(ids, len(config["terrains"])),
                         eta=jnp.asarray(config["eta"], jnp.float32), cell_size=jnp.asarray(config["cell_size_m"]),
                         origin=jnp.zeros(2))
    wp = world.default_params(terrain=terrain, vehicle=VehicleParams(**config["vehicle"]))
    wp = wp.replace(start_box=jnp.asarray(config["start_box"], jnp.float32))
    A, B = nominal_matrices(wp.vehicle)
    oracle = terrain_oracle_basis(B, jnp.asarray(config["eta"]))
    controllers = paper_gains.tracked_controllers(config["gains"], A, B, config["dt"], config["adaptation"],
                                                  CONTROLLERS, oracle_basis=oracle)
    n_steps = int(round(config["duration_s"] / config["dt"]))
    return world, wp, controllers, harness.velocity_reference_fn(config["reference"], n_steps, config["dt"]), n_steps


def run(seeds, config=None, out_dir="results/tracked_baseline", verbose=True) -> dict:
    config = default_config() if config is None else config
    world, wp, controllers, make_reference, n_steps = build(config)
    results, _ = harness.evaluate(world, wp, controllers, make_reference, seeds, n_steps, label="block_terrain",
                                  say=print if verbose else (lambda *a, **k: None), keep=False)
    summary = summary_dict("tracked_baseline", seeds, config, {"block_terrain": {"controllers": results}})
    write_summary(out_dir, summary)
    table = metrics_table(results)
    report = ["# Analytic tracked vehicle: PD vs constant Phi (40-seed baseline)", "",
              f"Seeds: {len(seeds)}; {config['duration_s']} s per run; terrains {config['terrains']} with eta "
              f"{config['eta']}; gains of tab:control_coeffs_sim; adaptation sign {config['adaptation']['gamma_sign']}"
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
