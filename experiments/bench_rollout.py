"""Closed-loop throughput: the analytic tracked world + composite adaptation (full law, exact form), constant Phi
and DNN Phi, JAX beside NumPy, with a roofline estimate.

Two closed loops, each in two implementations that compute the same thing (``tests/test_bench_rollout.py`` checks
them step for step):

* ``constant``: constant Phi (`eq:constant_phi`), one terrain (eta 0.6), theta_0 = 0;
* ``dnn``: an MLP basis as trained (x_dim 2 + feature_dim 40 -> 200 -> 200 -> 16, ReLU, random weights: the
  weights change values, not cost) on the 120 x 240-cell, 3-terrain block map with 40 features per cell,
  theta_0 = 1;
* ``dnn_fused`` (run by default on a GPU; ``--phi dnn_fused`` or ``dnn_fused:BLOCKxWARPSxCHUNK``): the same DNN
  closed loop as one Pallas kernel for the GPU (`envs.tracked_fused`; Pallas's interpreter on a CPU, slow, so not
  by default there), its per-seed state on chip for the whole run. Its NumPy loop, FLOP count and roofline are the
  DNN's;
* ``dnn_table`` (opt-in, ``--phi dnn_table``): the same DNN with its first layer's feature part precomputed per
  cell (`magic_jax.networks.first_layer_table`; 200 numbers per cell instead of 40 features), the same closed loop
  to float32 rounding. Its NumPy loop and FLOP count are the DNN's (the network it stands for); its traffic model
  counts the 2 x 200 numbers it gathers per step, so its roofline is bound by bytes and lower (1.6e9 steps/s on an
  H200 against 3.2e9). On an H200 it ran no faster than ``dnn`` (BENCHMARKS.md, fourteenth session).

JAX: `magic_jax.rollout.monte_carlo` (``lax.scan`` over time, ``vmap`` over seeds) in one jit call that returns
per-seed metrics (final theta, cumulative error), as a sweep does. NumPy: the same loop as a competent user writes
it, a Python loop over time vectorised over seeds (float32, ``np.linalg.solve`` for the 2 x 2 solves, the MLP as
three matmuls). Timing: compile once, then ``--repeats`` rounds alternating JAX and NumPy calls (so load drift hits
both); best call of each. Roofline: FLOPs per closed-loop step (XLA's count of one vmapped step, and the MLP's
analytic count) and bytes per step (a traffic model: per-seed state read and written, the reference sample, the
feature gather; the weights stay in cache) over the device's peak, measured here (matmul GFLOP/s, copy GB/s).

    python -m experiments.bench_rollout [--batches 1,4,16,40,256,1024] [--steps 1200] [--phi constant,dnn[,dnn_fused]]
                                        [--sweep-points 1000 [--sweep-seeds 40] [--sweep-budget-gib 2]]

Prints one JSON line per measurement and returns the records (``make bench`` writes them to
results/bench/summary.json). Runs unchanged on CPU and GPU; NumPy rows are skipped above ``--numpy-max``.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.terrain import TerrainMap, block_layout, relayout, uniform_terrain
from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.metrics import cumulative_error
from magic_jax.networks import first_layer_table, init_mlp_basis
from magic_jax.reference import random_velocity_reference
from magic_jax.rollout import monte_carlo
from magic_jax.vehicle import nominal_matrices

ETA, DT = 0.6, 0.05
GAINS = dict(k_d=[0.05, 0.1], gamma0=0.01, R=0.1, Q=1.0, lam=0.01)  # tab:control_coeffs_sim
FEATURE_DIM, HIDDEN, MAP_SHAPE, BLOCKS, CELL = 40, (200, 200), (120, 240), (4, 6), 0.25
MAP_ETA = (0.7, 1.0, 0.4)           # experiments.config.BlockMapConfig's sand / grass / ice
START_BOX = (10.0, 50.0, 5.0, 25.0)  # inside the map, as the training world
CPU_BATCHES = (1, 4, 16, 40, 256, 1024)
PHIS = ("constant", "dnn", "dnn_table", "dnn_fused")
# dnn_fused's seeds per kernel instance, Triton warps, column tile, pipeline stages, order of Phi's products, output
# tile (None: CHUNK; "-tiled128") and where the TF32 products' operands are rounded
# and how the first hidden layer is padded ("dnn_fused:BxWxC[xS][-ORDER[TILE]][-ROUNDING][-PADDING]",
# `envs.tracked_fused.fused_program`)
FUSED_DEFAULT = (128, 4, 64, 1, "resident", None, "half", None)   # padding None: the order's default
GPU_BATCHES = (1024, 4096, 16384, 65536, 262144, 1048576)


# ------------------------------------------------------------------------------------------- problems

def parse_phi(phi: str) -> tuple:
    """(name, fused setting or None) of a ``--phi`` entry: one of PHIS, or ``dnn_fused:BLOCKxWARPS[xCHUNK[xSTAGES]]``
    with an optional ``-ORDER[TILE]``, an optional ``-ROUNDING`` and an optional ``-PADDING`` (the fused kernel's
    settings, `envs.tracked_fused.fused_program`; missing fields from FUSED_DEFAULT); ``ValueError`` for anything
    else."""
    name, _, setting = phi.partition(":")
    if name not in PHIS or (setting and name != "dnn_fused"):
        raise ValueError(f"phi must be one of {PHIS} (dnn_fused:BLOCKxWARPSxCHUNK to set the kernel), got {phi!r}")
    if name != "dnn_fused":
        return name, None
    if not setting:
        return name, FUSED_DEFAULT
    from envs.tracked_fused import MLP_ORDERS, PADDINGS, ROUNDINGS, TILED_ORDERS

    numbers, *modes = setting.split("-")
    try:
        fused = tuple(int(x) for x in numbers.split("x"))
    except ValueError:
        fused = ()
    padding = modes.pop() if modes and modes[-1] in PADDINGS else FUSED_DEFAULT[7]
    rounding = modes.pop() if modes and modes[-1] in ROUNDINGS else FUSED_DEFAULT[6]
    mode = modes[0] if len(modes) == 1 else ""
    order, tile = mode.rstrip("0123456789"), mode[len(mode.rstrip("0123456789")):]
    if (len(fused) not in (2, 3, 4) or len(modes) > 1 or (modes and order not in MLP_ORDERS)
            or (tile and order not in TILED_ORDERS)):
        raise ValueError(f"dnn_fused's setting must be BLOCKxWARPS[xCHUNK[xSTAGES]][-ORDER[TILE]][-ROUNDING]"
                         f"[-PADDING] with ORDER one of {MLP_ORDERS} (tiled and transposed with an optional output "
                         f"tile, tiled128), ROUNDING one of {ROUNDINGS} and PADDING one of {PADDINGS}, e.g. "
                         f"dnn_fused:128x4x32 or "
                         f"dnn_fused:128x4x64-resident64-half-tail, got {phi!r}")
    return name, (fused + FUSED_DEFAULT[len(fused):4] + (order or FUSED_DEFAULT[4], int(tile) if tile else None)
                  + (rounding, padding))


class Problem:
    """World, params, controller and reference of one closed loop (``phi``: "constant", "dnn", "dnn_table": the
    same DNN with its first layer's feature part precomputed on the map, `magic_jax.networks.first_layer_table`, or
    "dnn_fused[:BxWxC[xS][-ORDER][-ROUNDING][-PADDING]]": the same DNN loop run by `envs.tracked_fused`
    (``self.fused`` its setting); the NumPy loop of both is the DNN's)."""

    def __init__(self, phi: str, steps: int):
        self.fused = parse_phi(phi)[1]
        self.phi, self.steps = phi, int(steps)
        if phi == "constant":
            self.world = TrackedAnalyticWorld(dt=DT)
            self.wp = self.world.default_params(terrain=uniform_terrain(ETA))
            basis, theta0 = constant_phi(), None
        else:
            k_tiles, k_net = jax.random.split(jax.random.key(1))
            self.world = TrackedAnalyticWorld(dt=DT, feature_dim=FEATURE_DIM, wrap_map=True)
            ids = block_layout(MAP_SHAPE, BLOCKS, len(MAP_ETA))
            h, w = MAP_SHAPE[0] // BLOCKS[0], MAP_SHAPE[1] // BLOCKS[1]
            tiles = jax.random.normal(k_tiles, (len(MAP_ETA), h, w, FEATURE_DIM)) + jnp.arange(len(MAP_ETA))[:, None,
                                                                                                     None, None]
            base = TerrainMap(terrain_ids=ids, features=jnp.zeros(MAP_SHAPE + (FEATURE_DIM,)),
                              eta=jnp.asarray(MAP_ETA, jnp.float32), cell_size=jnp.asarray(CELL, jnp.float32),
                              origin=jnp.zeros(2))
            terrain = relayout(base, ids, tiles)
            self.wp = self.world.default_params(terrain=terrain).replace(start_box=jnp.asarray(START_BOX))
            f = terrain.features.reshape(-1, FEATURE_DIM)
            basis = init_mlp_basis(k_net, n=2, m=2, n_theta=4, x_dim=2, feature_dim=FEATURE_DIM, hidden=HIDDEN,
                                   x_std=jnp.array([0.5, 0.3]), e_mean=f.mean(0), e_std=f.std(0))
            theta0 = jnp.ones(4)
        A, B = nominal_matrices(self.wp.vehicle)
        self.cp = make_controller(A, B, DT, basis, law="full", theta0=theta0, **GAINS)
        self.make_reference = _Reference(self.steps)
        self.numpy_world, self.numpy_wp, self.numpy_cp = self.world, self.wp, self.cp
        if phi == "dnn_table":
            table_basis, table = first_layer_table(basis, self.wp.terrain.features)
            self.world = self.world.with_feature_dim(table.shape[-1])
            self.wp = self.wp.replace(terrain=self.wp.terrain.replace(features=table))
            self.cp = self.cp.replace(basis=table_basis)

    def keys(self, batch: int):
        return jax.random.split(jax.random.key(0), batch)

    def jax_metrics(self):
        """jit((wp, cp, keys) -> (theta at the end, cumulative error)) of `magic_jax.rollout.monte_carlo`."""
        world, make_ref, steps = self.world, self.make_reference, self.steps
        if self.fused:
            from envs.tracked_fused import fused_program

            block, warps, chunk, stages, order, tile, rounding, padding = self.fused
            program = fused_program(world, self.wp, self.cp, make_ref, steps, block=block, num_warps=warps,
                                    chunk=chunk, num_stages=stages, order=order, tile=tile, rounding=rounding,
                                    padding=padding)

            def fused(wp, cp, keys):
                out = program(wp, cp, keys)
                return out["theta"], out["cumulative_error"]

            return jax.jit(fused)   # a jitted function, as the loop's (profile_rollout lowers it)

        def run(wp, cp, keys):
            traj = monte_carlo(world, wp, cp, make_ref, keys, steps)
            return traj.theta[:, -1], cumulative_error(traj.v, traj.v_ref, DT)

        return jax.jit(run)

    def numpy_inputs(self, batch: int) -> dict:
        """Everything the NumPy loop needs, as NumPy float32: start poses and references drawn by the same keys as
        `magic_jax.rollout.seeded_rollout`, the terrain, the basis weights and the gains."""
        keys = self.keys(batch)
        world, wp = self.numpy_world, self.numpy_wp

        def draw(key):
            k_world, k_ref = jax.random.split(key)
            ref = self.make_reference(k_ref)
            return world.reset(wp, k_world).q, ref.v, ref.v_dot

        q0, v_ref, v_dot = jax.vmap(draw)(keys)
        cp, t = self.numpy_cp, wp.terrain
        f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
        A, B = nominal_matrices(wp.vehicle)
        out = dict(q0=f32(q0), v_ref=f32(np.swapaxes(v_ref, 0, 1)), v_ref_dot=f32(np.swapaxes(v_dot, 0, 1)),
                   A=f32(A), B=f32(B), k_d=f32(cp.law.k_d), gamma0=f32(cp.adaptation.gamma0), Q=f32(cp.adaptation.Q),
                   R=f32(cp.adaptation.R), lam=float(cp.adaptation.lam), theta0=f32(cp.theta0),
                   theta_prior=f32(cp.theta_prior), dt=DT, substeps=world.substeps, ids=np.asarray(t.terrain_ids),
                   features=f32(t.features), eta=f32(t.eta), cell=float(t.cell_size), origin=f32(t.origin),
                   wrap=world.wrap_map, half_track=float(wp.half_track_width),
                   phi="constant" if self.phi == "constant" else "dnn")
        if self.phi == "constant":
            out["phi_matrix"] = f32(cp.basis.matrices)
        else:
            b = cp.basis
            p = b.params
            out["mlp"] = [(f32(p[f"dense_{i}"]["kernel"]), f32(p[f"dense_{i}"]["bias"]))
                          for i in range(len(HIDDEN) + 1)]
            out.update(x_mean=f32(b.x_mean), x_std=f32(b.x_std), e_mean=f32(b.e_mean), e_std=f32(b.e_std))
        return out


class _Reference:
    """make_reference for the bench (hashable by value, so the rollout cache and jit see one function per length)."""

    def __init__(self, steps):
        self.steps = steps

    def __call__(self, key):
        return random_velocity_reference(key, self.steps, DT)

    def __eq__(self, other):
        return type(other) is type(self) and other.steps == self.steps

    def __hash__(self):
        return hash((type(self).__name__, self.steps))


# ------------------------------------------------------------------------------------------- NumPy loop

def numpy_closed_loop(p: dict, steps: int | None = None, record: bool = False) -> dict:
    """The closed loop in NumPy, vectorised over seeds: observe (features under the tracks), Phi, residual of the last
    interval, `eq:main_controller`, the exact full-law adaptation (Kalman sign), RK4 of `eq:dynamicsAB` with the pose.

    Returns {"theta": (B, k), "cumulative_error": (B,)} and, with ``record``, per-step "u", "v", "theta" (T, B, ...).
    """
    f32 = np.float32
    A, B, k_d, R, Q, dt = p["A"], p["B"], p["k_d"], p["R"], p["Q"], f32(p["dt"])
    lam = f32(p["lam"])
    q = p["q0"].copy()
    nb = q.shape[0]
    steps = p["v_ref"].shape[0] if steps is None else steps
    k = p["theta0"].shape[0]
    v = np.zeros((nb, 2), f32)
    theta = np.tile(p["theta0"], (nb, 1))
    Gamma = np.tile(p["gamma0"], (nb, 1, 1))
    v_prev, u_prev, H_prev = np.zeros((nb, 2), f32), np.zeros((nb, 2), f32), np.zeros((nb, 2, k), f32)
    decay = f32(np.exp(-lam * dt))
    q_int = f32(-np.expm1(-2 * lam * dt) / (2 * lam)) * Q
    Rd = R / dt
    eye = np.eye(k, dtype=f32)
    ids, feats, eta, cell, origin = p["ids"], p["features"], p["eta"], f32(p["cell"]), p["origin"]
    hw, wh = f32(p["half_track"]), np.array([ids.shape[1], ids.shape[0]], f32) * cell
    hmax, wmax = ids.shape[0] - 1, ids.shape[1] - 1
    dnn = p["phi"] == "dnn"
    err = np.zeros(nb, f32)
    log = {"u": [], "v": [], "theta": []} if record else None

    def fold(xy):
        return origin + np.mod(xy - origin, wh) if p["wrap"] else xy

    def cells(xy):
        col = np.clip(np.floor((xy[:, 0] - origin[0]) / cell).astype(np.int32), 0, wmax)
        row = np.clip(np.floor((xy[:, 1] - origin[1]) / cell).astype(np.int32), 0, hmax)
        return row, col

    for t in range(steps):
        v_ref, v_ref_dot = p["v_ref"][t], p["v_ref_dot"][t]
        # Phi(x, E)
        if dnn:
            xy = fold(q[:, :2])
            lat = np.stack([-np.sin(q[:, 2]), np.cos(q[:, 2])], axis=-1)
            rl, cl = cells(xy + hw * lat)
            rr, cr = cells(xy - hw * lat)
            E = f32(0.5) * (feats[rl, cl] + feats[rr, cr])
            z = np.concatenate([(v - p["x_mean"]) / p["x_std"], (E - p["e_mean"]) / p["e_std"]], axis=-1)
            (W1, b1), (W2, b2), (W3, b3) = p["mlp"]
            z = np.maximum(z @ W1 + b1, 0)
            z = np.maximum(z @ W2 + b2, 0)
            phi = (z @ W3 + b3).reshape(nb, 2, 2, k)
        else:
            phi = np.broadcast_to(p["phi_matrix"], (nb, 2, 2, k))
        # residual of the last interval (zero before the first one)
        y = (v - v_prev) / dt - (f32(0.5) * (v + v_prev)) @ A.T - u_prev @ B.T
        if t == 0:
            y = np.zeros_like(y)
        s = v - v_ref
        err += np.sqrt((s * s).sum(-1))
        B_hat = B + np.einsum("bnmk,bk->bnm", phi, theta)
        r = k_d * s + v_ref @ A.T - v_ref_dot
        u = -np.linalg.solve(B_hat, r[..., None])[..., 0]
        H = np.einsum("bnmk,bm->bnk", phi, u)
        if record:
            log["u"].append(u), log["v"].append(v), log["theta"].append(theta)
        # adaptation: predict, Kalman update with the last interval's (H, y), tracking term with the current H
        theta = p["theta_prior"] + decay * (theta - p["theta_prior"])
        Gamma = decay**2 * Gamma + q_int
        S = np.einsum("bnk,bkl,bml->bnm", H_prev, Gamma, H_prev) + Rd
        K = np.linalg.solve(S, np.einsum("bnk,bkl->bnl", H_prev, Gamma)).transpose(0, 2, 1)
        theta = theta + np.einsum("bkn,bn->bk", K, y - np.einsum("bnk,bk->bn", H_prev, theta))
        I_KH = eye - np.einsum("bkn,bnl->bkl", K, H_prev)
        Gamma = I_KH @ Gamma @ I_KH.transpose(0, 2, 1) + K @ Rd @ K.transpose(0, 2, 1)
        Gamma = f32(0.5) * (Gamma + Gamma.transpose(0, 2, 1))
        theta = theta + dt * np.einsum("bkl,bnl,bn->bk", Gamma, H, s)
        # plant: RK4 of q_dot = S(q) v, v_dot = A v + eta B u (u held)
        Bu = eta[ids[cells(fold(q[:, :2]))]][:, None] * (u @ B.T)
        v_prev, u_prev, H_prev = v, u, H
        h = dt / p["substeps"]

        def f(qq, vv):
            return (np.stack([np.cos(qq[:, 2]) * vv[:, 0], np.sin(qq[:, 2]) * vv[:, 0], vv[:, 1]], axis=-1),
                    vv @ A.T + Bu)

        for _ in range(p["substeps"]):
            a1, b1_ = f(q, v)
            a2, b2_ = f(q + 0.5 * h * a1, v + 0.5 * h * b1_)
            a3, b3_ = f(q + 0.5 * h * a2, v + 0.5 * h * b2_)
            a4, b4_ = f(q + h * a3, v + h * b3_)
            q = q + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            v = v + h / 6 * (b1_ + 2 * b2_ + 2 * b3_ + b4_)
    out = {"theta": theta, "cumulative_error": err * dt}
    if record:
        out.update({name: np.stack(x) for name, x in log.items()})
    return out


# ------------------------------------------------------------------------------------------- roofline

def measured_peaks(seconds: float = 1.0) -> dict:
    """This device's float32 matmul GFLOP/s and copy GB/s, each from the best call of a jitted loop that repeats the
    operation ``reps`` times (so one call's dispatch, 10-30 us on a GPU, does not hide inside a 50 us matmul):
    n x n matmuls chained through ``fori_loop`` (n = 4096, 16 reps on a GPU; 2048, 1 rep on a CPU), and x * 1.0001
    in place on a buffer larger than the last-level cache (256 MiB, 8 reps on a GPU; 64 MiB, 1 rep on a CPU)."""
    gpu = jax.default_backend() != "cpu"
    n, mm_reps = (4096, 16) if gpu else (2048, 1)
    n_copy, copy_reps = (64 * 2**20, 8) if gpu else (16 * 2**20, 1)
    a = jax.random.normal(jax.random.key(0), (n, n)) / np.sqrt(n)    # keeps the chained products' scale

    def repeat(f, x, reps):   # one rep as the plain op (a loop of one is not always simplified away)
        return f(x) if reps == 1 else jax.lax.fori_loop(0, reps, lambda _, y: f(y), x)

    # a is the argument, not a constant of the program (64 MiB folded into it on a GPU)
    mm = jax.jit(lambda a: repeat(lambda x: x @ a, a, mm_reps))
    scale = jax.jit(lambda x: repeat(lambda y: y * 1.0001, x, copy_reps), donate_argnums=0)

    def best(f, arg, donated=False):
        warm = jax.block_until_ready(f(arg))
        arg = warm if donated else arg
        times, t_end = [], time.perf_counter() + seconds
        while time.perf_counter() < t_end or len(times) < 3:
            t0 = time.perf_counter()
            out = jax.block_until_ready(f(arg))
            times.append(time.perf_counter() - t0)
            arg = out if donated else arg
        return min(times)

    return {"matmul_gflops": mm_reps * 2 * n**3 / best(mm, a) / 1e9,
            "copy_gbs": copy_reps * 2 * 4 * n_copy / best(scale, jnp.ones((n_copy,), jnp.float32), donated=True) / 1e9,
            "how": f"measured: best jitted call of {mm_reps} chained {n}^3 float32 matmuls (XLA's default precision); "
                   f"of {copy_reps} x (x * 1.0001) in place on {4 * n_copy // 2**20} MiB (read + write)"}


def mlp_flops() -> int:
    """FLOPs of one MLP basis evaluation: three dense layers (2 per multiply-add), biases, ReLUs, normalisation."""
    dims = (2 + FEATURE_DIM, *HIDDEN, 16)
    return sum(2 * a * b + b for a, b in zip(dims[:-1], dims[1:])) + sum(HIDDEN) + 2 * dims[0]


def step_cost(problem: Problem, batch: int) -> dict:
    """XLA's FLOPs and bytes accessed of one closed-loop step (observe, reference, control, world step) per seed,
    from the cost analysis of that step vmapped over ``batch`` seeds, and the traffic model of this module's doc."""
    from magic_jax.control import control, init_controller

    world, wp, cp = problem.world, problem.wp, problem.cp

    def one(key):
        ws = world.reset(wp, key)
        ref_fn = problem.make_reference(key)
        rs = ref_fn.init(ws.q)
        return ws, init_controller(cp), rs, ref_fn

    carry = jax.vmap(one)(problem.keys(batch))

    def step(carry):
        def single(ws, cs, rs, ref_fn):
            obs = world.observe(wp, ws)
            ref, rs = ref_fn.step(rs, 1, obs.pose, DT)
            u, cs, _ = control(cp, cs, obs, ref)
            return world.step(wp, ws, u), cs, rs

        return jax.vmap(single)(*carry)

    cost = jax.jit(step).lower(carry).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    state_floats = sum(int(np.prod(x.shape[1:])) for x in jax.tree.leaves(carry[:3]))
    dnn = problem.phi != "constant"
    n_weights = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(cp.basis)) if dnn else 16
    gather = 2 * int(wp.terrain.features.shape[-1]) if dnn else 0
    # DRAM traffic per step: the per-seed state read and written, the reference sample, the feature gather. The
    # basis weights (206 KB for the MLP) stay in the L2 cache (2 MiB per core here, 50 MB on an H100) from one step
    # to the next, so they are not counted (with them, one seed on this CPU would be "above" the roofline).
    model_bytes = 4 * (2 * state_floats + 4 + gather)
    return {"weights_bytes": 4 * n_weights, "xla_flops_per_step": float(cost.get("flops", 0.0)) / batch,
            "xla_bytes_per_step": float(cost.get("bytes accessed", 0.0)) / batch,
            "mlp_flops_per_step": mlp_flops() if dnn else 0, "model_bytes_per_step": model_bytes,
            "state_floats_per_seed": state_floats}


def roofline(cost: dict, peaks: dict) -> dict:
    """Steps/s bound max(FLOPs / peak FLOP/s, bytes / peak B/s) with the larger of XLA's and the MLP's FLOP counts."""
    flops = max(cost["xla_flops_per_step"], cost["mlp_flops_per_step"])
    t = max(flops / (peaks["matmul_gflops"] * 1e9), cost["model_bytes_per_step"] / (peaks["copy_gbs"] * 1e9))
    return {"roofline_flops_per_step": flops, "roofline_steps_per_s": 1.0 / t}


# ------------------------------------------------------------------------------------------- timing

def bench_pair(problem: Problem, batch: int, repeats: int, numpy: bool, peaks: dict, common: dict) -> list:
    keys = problem.keys(batch)
    f = problem.jax_metrics()
    t0 = time.perf_counter()
    jax.block_until_ready(f(problem.wp, problem.cp, keys))
    compile_s = time.perf_counter() - t0
    inputs = problem.numpy_inputs(batch) if numpy else None
    jax_times, np_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(problem.wp, problem.cp, keys))
        jax_times.append(time.perf_counter() - t0)
        if numpy:
            t0 = time.perf_counter()
            numpy_closed_loop(inputs)
            np_times.append(time.perf_counter() - t0)
    steps = batch * problem.steps
    cost = step_cost(problem, batch)
    roof = roofline(cost, peaks)
    jax_rate = steps / min(jax_times)
    base = {"bench": "closed_loop", "phi": problem.phi, "batch": batch, "steps": problem.steps, **common}
    rows = [{**base, "impl": "jax", "seconds": min(jax_times), "compile_s": compile_s,
             "closed_loop_steps_per_s": jax_rate, **cost, **roof,
             "roofline_fraction": jax_rate / roof["roofline_steps_per_s"], "load_avg_1m": os.getloadavg()[0]}]
    if numpy:
        np_rate = steps / min(np_times)
        rows.append({**base, "impl": "numpy", "seconds": min(np_times), "closed_loop_steps_per_s": np_rate,
                     "roofline_fraction": np_rate / roof["roofline_steps_per_s"], "load_avg_1m": os.getloadavg()[0]})
        rows[0]["jax_over_numpy"] = jax_rate / np_rate
    return rows


def dnn_sweep(points: int, seeds: int, steps: int):
    """The benches' DNN-Phi sweep: (problem, keys, metric_fn, controllers) with ``controllers(lo, hi)`` the
    ``points`` controllers of Q log-spaced from lo to hi (times the identity) and the metric the cumulative error."""
    problem = Problem("dnn", steps)
    dt = problem.world.dt

    def metric_fn(traj):
        return {"cumulative_error": cumulative_error(traj.v, traj.v_ref, dt)}

    def controllers(lo, hi):
        return [problem.cp.replace(adaptation=problem.cp.adaptation.replace(Q=q * jnp.eye(4)))
                for q in np.geomspace(lo, hi, points)]

    return problem, problem.keys(seeds), metric_fn, controllers


def bench_sweep(points: int, seeds: int, steps: int, budget_gib: float, common: dict) -> dict:
    """`magic_jax.sweep.run_sweep` of ``points`` DNN-Phi controllers (Q from 0.1 to 10, log-spaced) x ``seeds`` seeds,
    twice: the first call compiles, the second (other Q values, same shapes) reuses the compiled chunks."""
    from magic_jax.sweep import run_sweep

    problem, keys, metric_fn, controllers = dnn_sweep(points, seeds, steps)
    out = {"bench": "sweep", "phi": "dnn", "points": points, "seeds": seeds, "steps": steps, **common}
    for label, cps in (("first", controllers(0.1, 10.0)), ("again", controllers(0.2, 20.0))):
        t0 = time.perf_counter()
        metrics, timing = run_sweep(problem.world, problem.wp, cps, problem.make_reference, keys, steps, metric_fn,
                                    memory_budget_bytes=budget_gib * 2**30)
        wall = time.perf_counter() - t0
        out[label] = {"wall_s": wall, "closed_loop_steps_per_s": timing["closed_loop_steps"] / wall,
                      "chunks": timing["chunks"], "first_chunk_s": timing["first_call_s"],
                      "compute_s": timing["compute_s"], "host_s": wall - timing["compute_s"],
                      "finite": bool(np.isfinite(metrics["cumulative_error"]).all()),
                      "load_avg_1m": os.getloadavg()[0]}
    out["closed_loop_steps"] = points * seeds * steps
    return out


def main(argv=None) -> list:
    from magic_jax.report import device_description, speed_settings

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default=None, help=f"default: {CPU_BATCHES} on CPU; {GPU_BATCHES} on GPU")
    p.add_argument("--numpy-max", type=int, default=1024, help="largest batch with a NumPy row")
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--phi", default=None, help="default: constant,dnn on a CPU; constant,dnn,dnn_fused on a GPU")
    p.add_argument("--sweep-points", type=int, default=0, help="also time a DNN-Phi sweep of this many points")
    p.add_argument("--sweep-seeds", type=int, default=40)
    p.add_argument("--sweep-budget-gib", type=float, default=2.0, help="run_sweep's memory budget")
    args = p.parse_args(argv)
    backend = jax.default_backend()
    args.phi = args.phi or ("constant,dnn" if backend == "cpu" else "constant,dnn,dnn_fused")
    for phi in [x for x in args.phi.split(",") if x]:
        try:
            parse_phi(phi)
        except ValueError as e:
            p.error(str(e))
    batches = args.batches or ",".join(map(str, CPU_BATCHES if backend == "cpu" else GPU_BATCHES))
    peaks = measured_peaks()
    common = {"device": device_description(), "backend": backend, "cpu_count": os.cpu_count(),
              "jax": jax.__version__, "numpy": np.__version__, "jax_devices": jax.device_count(),
              "env": speed_settings()}
    records = [{"bench": "peaks", **peaks, **common, "load_avg_1m": os.getloadavg()[0]}]
    print(json.dumps(records[0]), flush=True)
    for phi in [x for x in args.phi.split(",") if x]:
        problem = Problem(phi, args.steps)
        for b in [int(x) for x in batches.split(",") if x]:
            for row in bench_pair(problem, b, args.repeats, b <= args.numpy_max, peaks, common):
                print(json.dumps(row), flush=True)
                records.append(row)
    if args.sweep_points:
        row = bench_sweep(args.sweep_points, args.sweep_seeds, args.steps, args.sweep_budget_gib, common)
        print(json.dumps(row), flush=True)
        records.append(row)
    return records


if __name__ == "__main__":
    main()
