"""`make train`: offline meta-learning of the basis Phi (Algorithm `alg:training-v2`) from a driving log.

    python -m experiments train [--set data=PATH] [--set train.steps=N] [--set train.seed=S]
                                [--set out=DIR] [--set results=DIR] [--set collector.num_steps=N]

If the log at ``--data`` is missing it is first collected (random piecewise-constant inputs) on the
world of ``default_config()["world"]``: until the simulation-study world exists this is the analytic
tracked vehicle on the 4 x 6-block sand / grass / ice map of ``experiments.tracked_baseline`` (eta
0.7 / 1.0 / 0.4), the map periodic so a 2-hour drive stays on it, and features from the default
encoder (DINO ViT-S/16 when its weights are on disk, else the weight-free texture encoder) on the
procedural terrain images. N = 1 trajectory of 150 000 steps at dt = 0.05 s, as in `sec:simulation`.

Training writes orbax checkpoints with a JSON sidecar to ``--out`` and resumes from the latest one
when rerun (same seed: the resumed run ends with the same parameters as an uninterrupted one), then
writes ``training_curve.png`` and ``summary.json`` to ``--results``.
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np

from experiments.config import BlockMapConfig, Config
from magic_jax.meta_learning import TrainConfig

DEFAULT_DATA = "data/train/tracked_sim.npz"
DEFAULT_OUT = "checkpoints/basis"
DEFAULT_RESULTS = "results/train"
VEHICLES = ("tracked", "ackermann", "mjx_ackermann")


@dataclasses.dataclass(frozen=True)
class WorldConfig(BlockMapConfig):
    """The analytic tracked world on the block map with encoder features (`experiments.train.build_world`)."""

    obs_noise_std: tuple = (0.0, 0.0)
    encoder: str = "auto"
    image_seed: int = 0
    images: tuple | None = None   # the image each terrain slot shows (a generator name or a .png/.jpg file); None:
    night: bool = False           # the terrains' own; night darkens every image (the sim study's scenarios)


@dataclasses.dataclass(frozen=True)
class CollectorConfig(Config):
    """Random piecewise-constant driving (`magic_jax.dataset.collect`) that makes the log if it is missing."""

    num_trajectories: int = 1
    num_steps: int = 150_000
    u_low: tuple = (0.0, -1.0)
    u_high: tuple = (1.0, 1.0)
    hold_s: tuple = (0.5, 3.0)
    lpf_tau: float = 0.0
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class TrainRunConfig(Config):
    """``make train``: the log (``data``, collected on ``world`` by ``collector`` if missing), Algorithm 1's
    hyperparameters (``train``, `magic_jax.meta_learning.TrainConfig`), checkpoints (``out``) and results.

    ``vehicle`` names whose log is collected when ``data`` is missing: ``"tracked"`` (``world`` and ``collector``
    below), ``"ackermann"`` (the car's world and random driving of `experiments.ackermann`'s default config,
    ``collector.num_steps`` steps) or ``"mjx_ackermann"`` (the MJX car, identified first, and the random driving
    of `experiments.mjx_ackermann`'s default config). Training itself is the same Algorithm 1 for every vehicle."""

    vehicle: str = "tracked"
    data: str = DEFAULT_DATA
    out: str = DEFAULT_OUT
    results: str = DEFAULT_RESULTS
    world: WorldConfig = dataclasses.field(default_factory=WorldConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


def default_config() -> TrainRunConfig:
    """The experiment config: world and collector (to make the log if missing) and TrainConfig fields."""
    return TrainRunConfig()


# ----------------------------------------------------------------------------------------------------
# Data


def build_world(world_cfg: WorldConfig):
    """The analytic tracked world on the block map with encoder features; returns (world, params, A, B, info)."""
    import jax.numpy as jnp

    from envs.terrain import TerrainMap, block_layout
    from envs.tracked_analytic import TrackedAnalyticWorld
    from magic_jax.vehicle import nominal_matrices
    from magic_jax.vision.encoders import load_encoder
    from magic_jax.vision.feature_map import build_feature_map
    from magic_jax.vision.terrain_images import darken, generate_terrain, to_float

    encoder = load_encoder(world_cfg["encoder"])
    # Scenario overrides (experiments.sim_study): which image each terrain slot shows, and night darkening.
    names = world_cfg["images"] or world_cfg["terrains"]
    raw = [generate_terrain(name, world_cfg["image_seed"]) for name in names]
    if world_cfg["night"]:
        raw = [darken(img) for img in raw]
    images = jnp.stack([jnp.asarray(to_float(img)) for img in raw])
    feature_images = encoder(images)
    ids = block_layout(tuple(world_cfg["map_shape"]), tuple(world_cfg["blocks"]), len(world_cfg["terrains"]))
    features = build_feature_map(feature_images, ids, tuple(world_cfg["map_shape"]))
    terrain = TerrainMap(terrain_ids=ids, features=features, eta=jnp.asarray(world_cfg["eta"], jnp.float32),
                         cell_size=jnp.asarray(world_cfg["cell_size_m"], jnp.float32), origin=jnp.zeros(2))
    world = TrackedAnalyticWorld(dt=world_cfg["dt"], feature_dim=int(features.shape[-1]), wrap_map=True)
    params = world.default_params(terrain=terrain, vehicle=world_cfg["vehicle"])
    params = params.replace(start_box=jnp.asarray(world_cfg["start_box"], jnp.float32),
                            obs_noise_std=jnp.asarray(world_cfg["obs_noise_std"], jnp.float32))
    A, B = nominal_matrices(params.vehicle)
    return world, params, A, B, {"encoder": type(encoder).__name__, "feature_dim": int(features.shape[-1])}


def make_log(config: TrainRunConfig, path: str, print_fn=print) -> dict:
    """Collect the driving log on the configured world and save it (with how it was made) to ``path``."""
    import jax

    from magic_jax import dataset

    if config.vehicle == "ackermann":
        from experiments import ackermann

        return ackermann.collect_log(ackermann.default_config().replace(collect_steps=config.collector.num_steps),
                                     path, print_fn)
    if config.vehicle == "mjx_ackermann":
        from experiments import mjx_ackermann as mc

        cfg = mc.default_config()
        world, params = mc.build_world(cfg)
        law = mc.nominal_law(cfg, mc.identify(cfg, world, params))
        return mc.collect_log(cfg, world, params, law, path, print_fn)
    t0 = time.perf_counter()
    world, params, A, B, info = build_world(config["world"])
    c = config["collector"]
    log, how = dataset.collect(world, params, jax.random.key(c["seed"]), num_trajectories=c["num_trajectories"],
                               num_steps=c["num_steps"], A=A, B=B, u_low=c["u_low"], u_high=c["u_high"],
                               hold_s=tuple(c["hold_s"]), lpf_tau=c["lpf_tau"])
    how.update({"world_config": config["world"].to_dict(), "collector_config": c.to_dict(), **info,
                "command": "python -m experiments.train (collector)"})
    meta = dataset.save_log(path, log, how)
    print_fn(f"collected {c['num_trajectories']} x {c['num_steps']} steps ({info['encoder']}, feature_dim "
             f"{info['feature_dim']}) in {time.perf_counter() - t0:.1f} s -> {path}")
    return meta


# ----------------------------------------------------------------------------------------------------
# Outputs


def plot_training_curve(history: list, path: str, title: str = "") -> None:
    """Training and held-out window cost vs step (log scale), written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [(h["step"], h["loss"]) for h in history if "loss" in h]
    val = [(h["step"], h["val_loss"]) for h in history if "val_loss" in h]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    if train:
        ax.plot(*zip(*train), label="training windows (mean J)")
    if val:
        ax.plot(*zip(*val), "o-", label="held-out windows (mean J)")
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("window cost J (eq:training-objective)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.getpid()}-{os.path.basename(path)}")
    fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def format_progress(step: int, total: int, m: dict) -> str:
    parts = [f"step {step:>6d}/{total}"]
    if "loss" in m:
        parts.append(f"loss {m['loss']:.4e}  rmse {m['rmse']:.4f}")
    if "val_loss" in m:
        parts.append(f"val {m['val_loss']:.4e}  val_rmse {m['val_rmse']:.4f}")
    if "windows_per_s" in m:
        parts.append(f"{m['windows_per_s']:,.0f} windows/s")
    parts.append(f"{m['wall_s']:.1f} s")
    return "  ".join(parts)


# ----------------------------------------------------------------------------------------------------
# CLI


def validate_config(config: TrainRunConfig) -> None:
    """ValueError naming the field for a bad training config (checked by `experiments.cli` before any work)."""
    from magic_jax.meta_learning import validate_config as validate_train

    config = TrainRunConfig.coerce(config)
    if config.vehicle not in VEHICLES:
        raise ValueError(f"vehicle must be one of {VEHICLES}, got {config.vehicle!r}")
    validate_train(config.train)


def run(config: TrainRunConfig, print_fn=print):
    """Make the log if missing, train (resuming), write the curve and summary. Returns the TrainResult."""
    from magic_jax import dataset, report
    from magic_jax.checkpoint import TrainCheckpointer
    from magic_jax.meta_learning import RESUMABLE_FIELDS, train

    config = TrainRunConfig.coerce(config)
    tc = config.train
    path = config["data"]
    if not os.path.exists(path):
        print_fn(f"no driving log at {path}; collecting one")
        make_log(config, path, print_fn)
    log, meta = dataset.load_log(path)
    sha = meta.get("sha256") or dataset.log_hash(log)
    print_fn(f"data {path}: {log.num_trajectories} trajectories x {log.x.shape[1]} steps, dt {log.dt}, "
             f"feature_dim {log.feature_dim}, sha256 {sha[:12]}; device {report.device_description()}")
    run_info = {"train_config": tc.to_dict(),
                "data": {"path": os.path.abspath(path), "sha256": sha, "dt": log.dt, "feature_dim": log.feature_dim,
                         "made_by": meta.get("made_by", {})},
                "command": " ".join(["python -m experiments.train"] + sys.argv[1:])}
    ckpt = TrainCheckpointer(config["out"], run_info, resumable=RESUMABLE_FIELDS)
    if ckpt.latest_step is not None:
        print_fn(f"resuming from {config['out']} step {ckpt.latest_step}")
    from tqdm import tqdm

    start = ckpt.latest_step or 0
    bar = tqdm(total=tc.steps, initial=start, desc="train", unit="step", leave=False, disable=None)

    def progress(step, m):
        bar.update(step - bar.n)
        bar.set_postfix(loss=m.get("loss", m.get("val_loss")))
        line = format_progress(step, tc.steps, m)
        if not bar.disable and print_fn is print:
            bar.write(line)             # printed above the bar on a terminal
        else:
            print_fn(line)

    result = train(tc, log, progress_fn=progress, checkpointer=ckpt)
    bar.close()
    ckpt.close()
    results = config["results"]
    plot_training_curve(result.history, os.path.join(results, "training_curve.png"),
                        title=f"Algorithm 1, {tc.formulation} formulation, K = {tc.batch_windows}")
    last_val = [h for h in result.history if "val_loss" in h]
    summary = {
        "experiment": "train", "device": report.device_description(), "versions": report.versions(),
        "config": {"train": tc.to_dict(), "data": run_info["data"], "out": os.path.abspath(config["out"])},
        "wall_s_this_run": result.wall_s,
        "initial_val_loss": last_val[0]["val_loss"] if last_val else None,
        "final_val_loss": last_val[-1]["val_loss"] if last_val else None,
        "final_val_rmse": last_val[-1]["val_rmse"] if last_val else None,
        "theta_r": np.asarray(result.theta_r).tolist(),
        "theta_converged": np.asarray(result.theta_converged).tolist(),
        "history": result.history,
    }
    report.write_summary(results, summary)
    print_fn(f"done: final held-out loss {summary['final_val_loss']:.4e} (from {summary['initial_val_loss']:.4e}); "
             f"checkpoint {config['out']}, curve {results}/training_curve.png; {result.wall_s:.1f} s")
    return result


def main(argv=None):
    """``python -m experiments.train ...`` is ``python -m experiments train ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
