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

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.tracked_analytic import TerrainMap, TrackedAnalyticWorld, block_layout, one_hot_features
from experiments.cli import add_seed_args, seeds_from_args
from magic_jax.basis import constant_phi, terrain_oracle_basis
from magic_jax.control import make_controller
from magic_jax.metrics import cumulative_error_curve, seed_statistics
from magic_jax.reference import random_velocity_reference
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary
from magic_jax.rollout import run_monte_carlo, trajectory_metrics
from magic_jax.vehicle import VehicleParams, nominal_matrices


def default_config() -> dict:
    return {
        "dt": 0.05, "duration_s": 60.0, "map_shape": [120, 240], "blocks": [4, 6], "cell_size_m": 0.25,
        "terrains": ["sand", "grass", "ice"], "eta": [0.7, 1.0, 0.4],
        "vehicle": {"tau_v": 0.5, "tau_omega": 0.3, "k1": 1.0, "k2": 1.0, "x_icr": 0.0},
        "start_box": [10.0, 50.0, 5.0, 25.0],
        "reference": {"v_range": [0.0, 1.0], "omega_range": [-0.5, 0.5], "segment_range_s": [2.0, 6.0],
                      "tau_smooth_s": 0.5},
        # tab:control_coeffs_sim
        "gains": {"k_d": [0.05, 0.1], "gamma0": 0.01, "R": 0.1, "Q": 1.0, "lam": 0.01},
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
    g, a = config["gains"], config["adaptation"]
    common = dict(A=A, B=B, dt=config["dt"], **g, gamma_sign=a["gamma_sign"], discretisation=a["discretisation"])
    oracle = terrain_oracle_basis(B, jnp.asarray(config["eta"]))
    controllers = {
        "pd": make_controller(basis=constant_phi(), adapt=False, **common),
        "constant_phi_no_adapt": make_controller(basis=constant_phi(), adapt=False, **common),
        "constant_phi_diag": make_controller(basis=constant_phi(), law="diagonal", **common),
        "constant_phi_full": make_controller(basis=constant_phi(), law="full", **common),
        "oracle_phi_no_adapt": make_controller(basis=oracle, theta0=jnp.ones(4), adapt=False, **common),
        "oracle_phi_full": make_controller(basis=oracle, theta0=jnp.ones(4), law="full", **common),
    }
    r = config["reference"]
    n_steps = int(round(config["duration_s"] / config["dt"]))

    def make_reference(key):
        return random_velocity_reference(key, n_steps, config["dt"], v_range=tuple(r["v_range"]),
                                         omega_range=tuple(r["omega_range"]),
                                         segment_range=tuple(r["segment_range_s"]), tau_smooth=r["tau_smooth_s"])

    return world, wp, controllers, make_reference, n_steps


def run(seeds, config=None, out_dir="results/tracked_baseline", verbose=True) -> dict:
    config = default_config() if config is None else config
    world, wp, controllers, make_reference, n_steps = build(config)
    keys = jnp.stack([jax.random.key(int(s)) for s in seeds])
    results = {}
    for name, cp in controllers.items():
        t0 = time.time()
        traj = run_monte_carlo(world, wp, cp, make_reference, keys, n_steps)
        metrics = trajectory_metrics(traj, world.dt)
        results[name] = {m: seed_statistics(v) for m, v in metrics.items()}
        results[name]["singular_steps"] = int(np.asarray(traj.singular).sum())
        if verbose:
            print(f"  {name:24s} {time.time() - t0:6.2f} s  cumulative error median "
                  f"{results[name]['cumulative_error']['median']:.3f}", flush=True)
        del traj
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
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_seed_args(p)
    p.add_argument("--out", default="results/tracked_baseline")
    args = p.parse_args(argv)
    seeds = seeds_from_args(p, args)
    run(seeds, out_dir=args.out)


if __name__ == "__main__":
    main()
