"""Scaling over the devices of one host: the same DNN-Phi sweep, and the same meta-training, on one device and on all.

    python -m experiments.bench_scaling [--points 1639] [--seeds 40] [--steps 1200] [--runs-per-device 8192]
                                        [--train-steps 50] [--train-k 4096] [--train-log-steps 150000] [--skip-train]

Sweep: `magic_jax.sweep.run_sweep` of ``--points`` DNN-Phi controllers (the bench's closed loop,
`experiments.bench_rollout.Problem`, Q log-spaced) x ``--seeds`` seeds, through its ``mesh`` argument: first a mesh
of the first device, then one of every device. Both runs give each device chunks of the same ``--runs-per-device``
runs, so every device runs the same program on the same shapes; the bench reports whether the metrics are
bit-identical. They are with ``MAGIC_JAX_SMALL_OPS=1`` (as ``make bench`` and the GPU batch run it; checked on 4 CPU
devices by ``tests/test_bench_scaling.py``). With the controller's products as written (the default) they are not:
XLA compiles the partitioned program's adaptation step differently (BENCHMARKS.md, "Scaling"). Each mesh runs the
sweep twice (the first call compiles; the second, with other Q values, is the timed one). Scaling efficiency =
steps/s on N devices / (N x steps/s on one).

Training: meta-training steps (`experiments.bench_training.JaxRunner`: the default config, prefix formulation, each
step's chunks sharded over the devices, `magic_jax.sharding`) on a synthetic log of the simulation study's shape, in
two subprocesses, one restricted to one device (``CUDA_VISIBLE_DEVICES=0``, ``MAGIC_JAX_CPU_DEVICES=1``) and one with
every device: steps/s of the last of three equal calls of ``--train-steps``/3 steps (the first ones compile) and the
largest relative difference of the per-step losses.

On a CPU, ``MAGIC_JAX_CPU_DEVICES=4`` gives 4 devices (`magic_jax`). Every result is one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np


def _emit(row: dict) -> dict:
    print(json.dumps(row), flush=True)
    return row


def _common() -> dict:
    from magic_jax.report import device_description, speed_settings

    return {"device": device_description(), "backend": jax.default_backend(), "devices": jax.device_count(),
            "jax": jax.__version__, "env": speed_settings()}


def bench_sweep_scaling(points: int, seeds: int, steps: int, runs_per_device: int) -> dict:
    """The sweep on the first device and on all (see the module docstring); one record."""
    from experiments.bench_rollout import dnn_sweep
    from magic_jax.sharding import device_mesh
    from magic_jax.sweep import run_sweep

    problem, keys, metric_fn, controllers = dnn_sweep(points, seeds, steps)

    per_chunk = max(1, runs_per_device // seeds)      # points per device per chunk
    runs = {}
    out = {"bench": "sweep_scaling", "phi": "dnn", "points": points, "seeds": seeds, "steps": steps,
           "runs_per_device": per_chunk * seeds, "closed_loop_steps": points * seeds * steps, **_common()}
    meshes = [("one", device_mesh(jax.devices()[:1]))]
    if jax.device_count() > 1:
        meshes.append(("all", device_mesh()))
    for label, mesh in meshes:
        n = int(mesh.devices.size)
        row = {"n_devices": n}
        for call, cps in (("first", controllers(0.1, 10.0)), ("timed", controllers(0.2, 20.0))):
            t0 = time.perf_counter()
            metrics, timing = run_sweep(problem.world, problem.wp, cps, problem.make_reference, keys, steps,
                                        metric_fn, chunk_points=per_chunk * n, mesh=mesh)
            wall = time.perf_counter() - t0
            row[f"{call}_wall_s"] = wall
            row[f"{call}_closed_loop_steps_per_s"] = points * seeds * steps / wall
            row["chunks"] = timing["chunks"]
        runs[label] = metrics["cumulative_error"]
        row["finite"] = bool(np.isfinite(metrics["cumulative_error"]).all())
        out[label] = row
    if "all" in out:
        n = out["all"]["n_devices"]
        out["scaling_efficiency"] = out["all"]["timed_closed_loop_steps_per_s"] / (
            n * out["one"]["timed_closed_loop_steps_per_s"])
        out["bit_identical"] = bool(np.array_equal(runs["one"], runs["all"]))
        rel = np.abs(runs["one"] - runs["all"]) / np.maximum(np.abs(runs["one"]), 1e-30)
        out["max_rel_difference"] = float(np.nanmax(rel))
    return _emit(out)


def train_worker(train_steps: int, k: int, log_steps: int) -> dict:
    """``train_steps`` meta-training steps on the devices this process sees, as three equal calls of
    `experiments.bench_training.JaxRunner`: per-step losses and the rate of the last call (the first compiles; the
    second may too, for the shardings its input state now has)."""
    from experiments.bench_training import JaxRunner
    from magic_jax import dataset, meta_learning as ml

    log, _, _ = dataset.synthetic_log(jax.random.key(0), num_trajectories=1, num_steps=log_steps, feature_dim=384)
    cfg = ml.TrainConfig()
    runner = JaxRunner(cfg, ml.prepare(cfg, log), k, "prefix", steps_per_call=max(1, train_steps // 3))
    losses, times = [np.asarray(runner.metrics["loss"])], [runner.extra["first_call_s"]]   # the first call compiled
    for _ in range(2):
        t0 = time.perf_counter()
        runner()
        times.append(time.perf_counter() - t0)
        losses.append(np.asarray(runner.metrics["loss"]))
    per_call = runner.steps_per_call
    return {"n_devices": jax.device_count(), "steps": per_call * len(times), "calls_s": times, "timed_steps": per_call,
            "steps_per_s": per_call / times[-1], "windows_per_s": k * per_call / times[-1],
            "loss": np.concatenate(losses).tolist()}


def bench_train_scaling(train_steps: int, k: int, log_steps: int) -> dict:
    """``train_worker`` restricted to one device and with every device, each in its own process."""
    results = {}
    for label in ("one", "all"):
        env = dict(os.environ)
        if label == "one":
            env.update(CUDA_VISIBLE_DEVICES="0", MAGIC_JAX_CPU_DEVICES="1")
        cmd = [sys.executable, "-m", "experiments.bench_scaling", "--train-worker", "--train-steps", str(train_steps),
               "--train-k", str(k), "--train-log-steps", str(log_steps)]
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if p.returncode != 0:
            raise RuntimeError(f"training worker ({label}) failed: {p.stderr[-2000:]}")
        results[label] = json.loads(p.stdout.strip().splitlines()[-1])
    one, every = results["one"], results["all"]
    a, b = np.asarray(one.pop("loss")), np.asarray(every.pop("loss"))
    out = {"bench": "train_scaling", "K": k, "log_steps": log_steps, **_common(), "one": one, "all": every,
           "loss_max_rel_difference": float(np.max(np.abs(a - b) / np.abs(a))),
           "loss_first_last": [float(a[0]), float(a[-1])]}
    if every["n_devices"] > 1:
        out["scaling_efficiency"] = every["steps_per_s"] / (every["n_devices"] * one["steps_per_s"])
    return _emit(out)


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=1639, help="sweep points (x 40 seeds: 65 560 closed loops)")
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--steps", type=int, default=1200, help="closed-loop steps per run (1 200: 60 s)")
    p.add_argument("--runs-per-device", type=int, default=8192, help="runs per device per sweep chunk")
    p.add_argument("--train-steps", type=int, default=50)
    p.add_argument("--train-k", type=int, default=4096, help="windows per training step")
    p.add_argument("--train-log-steps", type=int, default=150_000)
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--skip-sweep", action="store_true")
    p.add_argument("--train-worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    for name in ("points", "seeds", "steps", "runs_per_device", "train_steps", "train_k", "train_log_steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.train_worker:
        print(json.dumps(train_worker(args.train_steps, args.train_k, args.train_log_steps)), flush=True)
        return []
    records = []
    if not args.skip_sweep:
        records.append(bench_sweep_scaling(args.points, args.seeds, args.steps, args.runs_per_device))
    if not args.skip_train:
        records.append(bench_train_scaling(args.train_steps, args.train_k, args.train_log_steps))
    return records


if __name__ == "__main__":
    main()
