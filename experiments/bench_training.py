"""Training throughput (Algorithm `alg:training-v2`): windows per second of one optimiser step.

    python -m experiments.bench_training [--ks 70,4096] [--train-steps N] [--skip-train] [--quick]

Measures, on whatever device JAX finds (CPU, or a CUDA GPU, unchanged):

* ``jax_prefix`` and ``jax_direct``: one full step (sample K windows, Phi, ridge solves, cost, gradient,
  Adam, spectral projection), jitted, 10 steps per call (1 for direct at K > 1000), for each K;
* ``numpy_reference``: a straightforward NumPy version of the same loss and update (windows sampled as
  in Algorithm 1, a Python loop over windows, hand-written backward pass, Adam, exact spectral norms via
  SVD); its loss and gradient are checked against JAX's direct formulation on the same windows first;
* ``train_run``: the whole default training run (``experiments.train.default_config()``) including
  compilation, validation and the converged-theta pass, on a log of the simulation study's size.

Data: a synthetic log of the simulation study's shape (N = 1 trajectory of 150 000 steps at dt = 0.05 s,
feature dimension 384 = DINO ViT-S/16), the paper's network (two hidden layers of 200, 16 outputs).
For each K the implementations are timed round-robin (one call each per round, at least 5 rounds and
``--min-time`` seconds; 2 rounds at K > 1000), so a shared machine's load changes hit them alike; the
best call gives ``windows_per_s``, the median ``windows_per_s_median``. Every result is one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from magic_jax import dataset, meta_learning as ml


def device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": getattr(d, "device_kind", ""), "device_count": jax.device_count(),
            "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "loadavg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def emit(record: dict) -> None:
    print(json.dumps(record), flush=True)


# ----------------------------------------------------------------------------------------------------
# NumPy reference


def numpy_params(basis) -> dict:
    """Kernel/bias arrays (float32) of a relu MLPBasis, in layer order, plus normalisation stats."""
    if basis.activation != "relu":
        raise ValueError("the NumPy reference implements the relu network only")
    layers = [(np.array(basis.params[f"dense_{i}"]["kernel"]), np.array(basis.params[f"dense_{i}"]["bias"]))
              for i in range(len(basis.hidden) + 1)]
    return {"layers": layers, "x_mean": np.asarray(basis.x_mean), "x_std": np.asarray(basis.x_std),
            "e_mean": np.asarray(basis.e_mean), "e_std": np.asarray(basis.e_std),
            "shape": (basis.n, basis.m, basis.n_theta)}


def numpy_window_loss_and_grad(p: dict, x, u, E, y, lambda_r: float, theta_r):
    """J = sum ||y - H theta*||^2 of one window and dJ/d(layers), by hand (forward, ridge, backward)."""
    n, m, k = p["shape"]
    z = np.concatenate([(x - p["x_mean"]) / p["x_std"], (E - p["e_mean"]) / p["e_std"]], axis=1)
    acts = [z]
    for W, b in p["layers"][:-1]:
        acts.append(np.maximum(acts[-1] @ W + b, 0.0))
    W_out, b_out = p["layers"][-1]
    phi = (acts[-1] @ W_out + b_out).reshape(-1, n, m, k)
    H = np.einsum("tamk,tm->tak", phi, u)
    A = np.einsum("tak,tal->kl", H, H)
    M = A + lambda_r * np.eye(k, dtype=A.dtype)
    theta = np.linalg.solve(M, np.einsum("tak,ta->k", H, y) + lambda_r * theta_r)
    r = y - H @ theta
    J = float(np.sum(r * r))
    # backward: explicit dependence of J on H, then through theta* = M^-1 (H'y + lambda theta_r)
    g_theta = -2.0 * np.einsum("tak,ta->k", H, r)
    zeta = np.linalg.solve(M, g_theta)                    # M symmetric
    dA = -np.outer(zeta, theta)
    dH = -2.0 * r[:, :, None] * theta[None, None, :] + H @ (dA + dA.T) + y[:, :, None] * zeta[None, None, :]
    d_out = (dH[:, :, None, :] * u[:, None, :, None]).reshape(len(x), -1)
    grads = []
    g = d_out
    grads.append((acts[-1].T @ g, g.sum(0)))
    for i in range(len(p["layers"]) - 2, -1, -1):
        g = (g @ p["layers"][i + 1][0].T) * (acts[i + 1] > 0)
        grads.append((acts[i].T @ g, g.sum(0)))
    return J, grads[::-1]


def numpy_minibatch_loss_and_grad(p: dict, log_np: dict, windows, lambda_r: float, theta_r):
    """Mean J over windows [(traj, start, length), ...] and its gradient, one window at a time."""
    total, grads = 0.0, None
    for traj, start, length in windows:
        sl = slice(start, start + length)
        J, g = numpy_window_loss_and_grad(p, log_np["x"][traj, sl], log_np["u"][traj, sl], log_np["E"][traj, sl],
                                          log_np["y"][traj, sl], lambda_r, theta_r)
        total += J
        grads = g if grads is None else [(a + c, b + d) for (a, b), (c, d) in zip(grads, g)]
    K = len(windows)
    return total / K, [(a / K, b / K) for a, b in grads]


class NumpyTrainer:
    """Algorithm 1 in NumPy: i.i.d. windows, the loss and gradient above, Adam, spectral projection."""

    def __init__(self, p: dict, config: ml.TrainConfig, log_np: dict, train_length: np.ndarray, l_min: int,
                 l_max: int, seed: int = 0):
        self.p, self.config, self.log, self.train_length = p, config, log_np, train_length
        self.l_min, self.l_max = l_min, l_max
        self.rng = np.random.default_rng(seed)
        self.m = [(np.zeros_like(W), np.zeros_like(b)) for W, b in p["layers"]]
        self.v = [(np.zeros_like(W), np.zeros_like(b)) for W, b in p["layers"]]
        self.t = 0
        self.theta_r = np.asarray(ml.theta_r_vector(config))

    def sample(self, K: int):
        traj = self.rng.integers(0, len(self.train_length), K)
        length = self.rng.integers(self.l_min, self.l_max + 1, K)
        start = self.rng.integers(0, self.train_length[traj] - length + 1)
        return list(zip(traj.tolist(), start.tolist(), length.tolist()))

    def step(self, K: int) -> float:
        loss, grads = numpy_minibatch_loss_and_grad(self.p, self.log, self.sample(K), self.config.lambda_r,
                                                    self.theta_r)
        self.t += 1
        lr, b1, b2, eps = self.config.learning_rate, 0.9, 0.999, 1e-8
        new_layers = []
        for i, ((W, b), (gW, gb)) in enumerate(zip(self.p["layers"], grads)):
            mW, mb = self.m[i]
            vW, vb = self.v[i]
            mW, mb = b1 * mW + (1 - b1) * gW, b1 * mb + (1 - b1) * gb
            vW, vb = b2 * vW + (1 - b2) * gW ** 2, b2 * vb + (1 - b2) * gb ** 2
            self.m[i], self.v[i] = (mW, mb), (vW, vb)
            c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
            W = W - lr * (mW / c1) / (np.sqrt(vW / c2) + eps)
            b = b - lr * (mb / c1) / (np.sqrt(vb / c2) + eps)
            sigma = np.linalg.norm(W, 2)                                  # exact (SVD)
            W = W * min(1.0, self.config.spectral_bound / sigma)         # line:specnorm
            new_layers.append((W, b))
        self.p["layers"] = new_layers
        return loss


# ----------------------------------------------------------------------------------------------------
# Measurements


def _rates(K: int, times: list, steps_per_call: int) -> dict:
    best, median = float(np.min(times)), float(np.median(times))
    return {"windows_per_s": K * steps_per_call / best, "windows_per_s_median": K * steps_per_call / median,
            "step_ms": 1e3 * best / steps_per_call, "step_ms_median": 1e3 * median / steps_per_call}


class JaxRunner:
    """One formulation's jitted training steps (``steps_per_call`` per call), compiled on construction; ``metrics``
    holds the last call's per-step metrics."""

    def __init__(self, config: ml.TrainConfig, prep: ml.Prepared, K: int, formulation: str,
                 steps_per_call: int | None = None):
        self.name, self.K, self.prep = f"jax_{formulation}", K, prep
        cfg = config.replace(batch_windows=K, formulation=formulation)
        k_init, k_train = jax.random.split(jax.random.key(0))
        basis = ml.init_basis(cfg, prep, k_init)
        opt = ml.make_optimizer(cfg)
        self.state = ml.TrainState(basis.params, opt.init(basis.params), jnp.zeros((), jnp.int32))
        self.run = ml.make_train_steps(cfg, prep, basis, opt, k_train)
        # steps per jit call (default): enough to hide dispatch, one when a step takes seconds
        if steps_per_call is None:
            steps_per_call = 1 if (formulation == "direct" and K > 1000) else 10
        self.steps_per_call = int(steps_per_call)
        self.extra = {"phi_evals_per_step": (cfg.chunks_per_step * prep.chunk_pad if formulation == "prefix"
                                             else K * prep.l_max)}
        t0 = time.perf_counter()
        self()
        self.extra["first_call_s"] = time.perf_counter() - t0

    def __call__(self):
        self.state, self.metrics = self.run(self.state, self.prep.arrays, self.prep.train_offset,
                                            self.prep.train_length, n_steps=self.steps_per_call)
        jax.block_until_ready(self.metrics)


class NumpyRunner:
    """The NumPy reference, one step per call."""

    def __init__(self, config: ml.TrainConfig, prep: ml.Prepared, log_np: dict, K: int):
        self.name, self.K, self.steps_per_call, self.extra = "numpy_reference", K, 1, {}
        basis = ml.init_basis(config, prep, jax.random.key(0))
        self.trainer = NumpyTrainer(numpy_params(basis), config, log_np, np.asarray(prep.train_length),
                                    prep.l_min, prep.l_max)

    def __call__(self):
        self.trainer.step(self.K)


def measure_interleaved(runners: list, min_time: float, min_rounds: int, max_rounds: int) -> list[dict]:
    """Time the runners round-robin (one call each per round), so load changes on a shared machine hit
    every implementation alike. Reports per implementation the best and the median call."""
    times = {r.name: [] for r in runners}
    loads = []
    t_start = time.perf_counter()
    for round_ in range(max_rounds):
        for r in runners:
            t0 = time.perf_counter()
            r()
            times[r.name].append(time.perf_counter() - t0)
        loads.append(os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"))
        if round_ + 1 >= min_rounds and time.perf_counter() - t_start >= min_time:
            break
    return [{"bench": "training_step", "impl": r.name, "K": r.K, **_rates(r.K, times[r.name], r.steps_per_call),
             "steps_timed": len(times[r.name]) * r.steps_per_call, "rounds": len(times[r.name]),
             "loadavg_1m_min": min(loads), "loadavg_1m_max": max(loads), **r.extra} for r in runners]


def check_numpy_against_jax(config, prep, log_np, K: int = 8) -> dict:
    """Max relative difference of the NumPy reference's loss and gradient vs JAX (direct) on K windows."""
    basis = ml.init_basis(config, prep, jax.random.key(5))
    w = ml.sample_windows(jax.random.key(6), prep.train_offset, prep.train_length, K, prep.l_min, prep.l_max)
    theta_r = ml.theta_r_vector(config)

    def loss(params):
        J, _ = ml.direct_window_costs(basis.replace(params=params), prep.arrays, w, prep.l_max, config.lambda_r,
                                      theta_r, config.direct_microbatch)
        return J.mean()

    jl, jg = jax.jit(jax.value_and_grad(loss))(basis.params)
    windows = list(zip(*(np.asarray(a).tolist() for a in w)))
    nl, ng = numpy_minibatch_loss_and_grad(numpy_params(basis), log_np, windows, config.lambda_r, np.asarray(theta_r))
    rel_g = 0.0
    for i, (gW, gb) in enumerate(ng):
        for mine, theirs in ((gW, jg[f"dense_{i}"]["kernel"]), (gb, jg[f"dense_{i}"]["bias"])):
            theirs = np.asarray(theirs)
            rel_g = max(rel_g, float(np.max(np.abs(mine - theirs)) / (np.max(np.abs(theirs)) + 1e-30)))
    return {"loss_rel_diff": abs(nl - float(jl)) / abs(float(jl)), "grad_max_rel_diff": rel_g}


def bench_train_run(log, cfg: ml.TrainConfig) -> dict:
    t0 = time.perf_counter()
    result = ml.train(cfg, log)
    wall = time.perf_counter() - t0
    val = [h for h in result.history if "val_loss" in h]
    steady = [h["windows_per_s"] for h in result.history[2:] if "windows_per_s" in h]
    return {"bench": "train_run", "steps": cfg.steps, "K": cfg.batch_windows, "formulation": cfg.formulation,
            "wall_s": wall, "steady_windows_per_s": float(np.median(steady)) if steady else None,
            "initial_val_loss": val[0]["val_loss"], "final_val_loss": val[-1]["val_loss"],
            "note": "includes compilation, validation, converged-theta pass; excludes data generation"}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ks", default="70,4096", help="comma-separated minibatch sizes K")
    p.add_argument("--num-steps", type=int, default=150_000, help="steps of the synthetic trajectory")
    p.add_argument("--feature-dim", type=int, default=384)
    p.add_argument("--min-time", type=float, default=10.0, help="seconds of interleaved timing per K")
    p.add_argument("--skip-numpy", action="store_true")
    p.add_argument("--skip-direct", action="store_true")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--train-steps", type=int, default=None, help="steps of the training run (default: config's)")
    p.add_argument("--quick", action="store_true", help="small log and K (smoke test of this script)")
    args = p.parse_args(argv)
    ks = [int(k) for k in args.ks.split(",") if k.strip()]
    if args.quick:
        args.num_steps, args.feature_dim, args.min_time, ks = 3000, 16, 0.2, [8, 64]
        args.train_steps = args.train_steps or 20

    info = device_info()
    emit({"bench": "device", **info, "jax": jax.__version__})
    t0 = time.perf_counter()
    log, _, _ = dataset.synthetic_log(jax.random.key(0), num_trajectories=1, num_steps=args.num_steps,
                                      feature_dim=args.feature_dim)
    emit({"bench": "data", "num_trajectories": 1, "num_steps": args.num_steps, "feature_dim": args.feature_dim,
          "dt": log.dt, "seconds": time.perf_counter() - t0})
    config = ml.TrainConfig()
    if args.quick:
        config = config.replace(window_max_s=5.0, chunk_s=10.0, hidden=(32, 32))
    prep = ml.prepare(config, log)
    log_np = {k: np.asarray(getattr(log, k)) for k in ("x", "u", "E", "y")}
    base = {"device": f"{info['platform']}:{info['device_kind']}", "feature_dim": args.feature_dim,
            "hidden": list(config.hidden), "chunk_s": config.chunk_s, "chunks_per_step": config.chunks_per_step}

    if not args.skip_numpy:
        emit({"bench": "numpy_check", **check_numpy_against_jax(config, prep, log_np), **base})
    for K in ks:
        runners = [JaxRunner(config, prep, K, "prefix")]
        if not args.skip_direct:
            runners.append(JaxRunner(config, prep, K, "direct"))
        if not args.skip_numpy:
            runners.append(NumpyRunner(config, prep, log_np, K))
        big = K > 1000 and len(runners) > 1
        for record in measure_interleaved(runners, args.min_time, min_rounds=2 if big else 5,
                                          max_rounds=2 if big else 200):
            emit({**record, **base})
    if not args.skip_train:
        from experiments.train import default_config

        train_cfg = config if args.quick else default_config().train
        if args.train_steps is not None:
            train_cfg = train_cfg.replace(steps=args.train_steps, log_every=min(train_cfg.log_every, args.train_steps))
        emit({**bench_train_run(log, train_cfg), **base})


if __name__ == "__main__":
    main()
