"""Closed-loop throughput: analytic tracked world + constant-Phi composite adaptation (full law, exact form).

Prints one JSON line per measurement: JAX (jit, lax.scan over time, vmap over seeds) at several batch
sizes, with compile time, beside a straightforward NumPy implementation of the same equations (time loop
in Python, vectorised over seeds). Runs unchanged on CPU and GPU.

    python -m experiments.bench_rollout [--batches 1,40,1024,4096] [--steps 1200]
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from magic_jax.reference import random_velocity_reference
from magic_jax.rollout import monte_carlo
from envs.terrain import uniform_terrain
from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.vehicle import nominal_matrices

ETA, DT = 0.6, 0.05
GAINS = dict(k_d=[0.05, 0.1], gamma0=0.01, R=0.1, Q=1.0, lam=0.01)  # tab:control_coeffs_sim


def jax_steps_per_s(batch: int, steps: int, repeats: int = 3) -> dict:
    world = TrackedAnalyticWorld(dt=DT)
    wp = world.default_params(terrain=uniform_terrain(ETA))
    A, B = nominal_matrices(wp.vehicle)
    cp = make_controller(A, B, DT, constant_phi(), law="full", **GAINS)
    keys = jax.random.split(jax.random.key(0), batch)
    f = jax.jit(lambda cp, keys: monte_carlo(world, wp, cp, lambda k: random_velocity_reference(k, steps, DT),
                                             keys, steps).theta[:, -1])
    t0 = time.perf_counter()
    jax.block_until_ready(f(cp, keys))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(cp, keys))
        times.append(time.perf_counter() - t0)
    best = min(times)
    return {"impl": "jax", "batch": batch, "steps": steps, "seconds": best, "compile_s": compile_s,
            "closed_loop_steps_per_s": batch * steps / best}


def numpy_steps_per_s(batch: int, steps: int) -> dict:
    """Same closed loop in NumPy: controller, full-law exact adaptation (Kalman sign), RK4 plant."""
    rng = np.random.default_rng(0)
    A = np.diag([-2.0, -1.0 / 0.3])
    B = np.diag([2.0, 1.0 / 0.3])
    k_d = np.array([0.05, 0.1])
    R, Q, lam = 0.1 * np.eye(2), np.eye(4), 0.01
    phi = np.eye(4).reshape(2, 2, 4)
    v_ref = rng.uniform(-1, 1, size=(steps, batch, 2))
    v = np.zeros((batch, 2))
    theta = np.zeros((batch, 4))
    Gamma = np.tile(0.01 * np.eye(4), (batch, 1, 1))
    v_prev, u_prev, H_prev = np.zeros((batch, 2)), np.zeros((batch, 2)), np.zeros((batch, 2, 4))
    t0 = time.perf_counter()
    for k in range(steps):
        y = (v - v_prev) / DT - (0.5 * (v + v_prev)) @ A.T - u_prev @ B.T
        s = v - v_ref[k]
        B_hat = B + np.einsum("nmk,bk->bnm", phi, theta)
        r = k_d * s + v_ref[k] @ A.T
        u = -np.linalg.solve(B_hat, r[..., None])[..., 0]
        H = np.einsum("nmk,bm->bnk", phi, u)
        # predict
        decay = np.exp(-lam * DT)
        theta = decay * theta
        Gamma = decay**2 * Gamma + (1 - np.exp(-2 * lam * DT)) / (2 * lam) * Q
        # update (Kalman, n x n innovation)
        Rd = R / DT
        S = np.einsum("bnk,bkl,bml->bnm", H_prev, Gamma, H_prev) + Rd
        K = np.linalg.solve(S, np.einsum("bnk,bkl->bnl", H_prev, Gamma)).transpose(0, 2, 1)
        theta = theta + np.einsum("bkn,bn->bk", K, y - np.einsum("bnk,bk->bn", H_prev, theta))
        I_KH = np.eye(4) - np.einsum("bkn,bnl->bkl", K, H_prev)
        Gamma = I_KH @ Gamma @ I_KH.transpose(0, 2, 1) + K @ Rd @ K.transpose(0, 2, 1)
        theta = theta + DT * np.einsum("bkl,bnl,bn->bk", Gamma, H, s)
        # plant: RK4 of v_dot = A v + eta B u (two substeps)
        v_prev, u_prev, H_prev = v, u, H
        h = DT / 2
        for _ in range(2):
            f = lambda z: z @ A.T + ETA * u @ B.T
            k1 = f(v); k2 = f(v + 0.5 * h * k1); k3 = f(v + 0.5 * h * k2); k4 = f(v + h * k3)
            v = v + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    seconds = time.perf_counter() - t0
    return {"impl": "numpy", "batch": batch, "steps": steps, "seconds": seconds,
            "closed_loop_steps_per_s": batch * steps / seconds}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default=None, help="default: 1,40 on CPU; 1,40,1024,4096,16384 on GPU")
    p.add_argument("--numpy-batches", default="1,40")
    p.add_argument("--steps", type=int, default=1200)
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{getattr(jax.devices()[0], 'device_kind', '')}"
    if args.batches is None:
        args.batches = "1,40" if jax.devices()[0].platform == "cpu" else "1,40,1024,4096,16384"
    for b in [int(x) for x in args.batches.split(",") if x]:
        print(json.dumps({"bench": "closed_loop", "device": device, **jax_steps_per_s(b, args.steps)}), flush=True)
    for b in [int(x) for x in args.numpy_batches.split(",") if x]:
        print(json.dumps({"bench": "closed_loop", "device": "numpy-cpu", **numpy_steps_per_s(b, args.steps)}),
              flush=True)


if __name__ == "__main__":
    main()
