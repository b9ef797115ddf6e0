"""Throughput of the MJX tracked vehicle: physics steps per second vs batch size, and JIT compile time.

Prints one JSON object per line (nothing else on stdout):

- ``mjx_physics``: ``vmap`` over worlds (none at batch 1) of a ``lax.scan`` of ``mjx.step`` (the flat scene, every world with
  its own track commands), physics steps/s = batch * steps / wall time;
- ``mjx_world``: the same through ``MjxTrackedWorld.step`` (20 Hz control steps of 10 physics substeps,
  with the per-wheel terrain friction update and degradation), reported in physics steps/s too;
- ``mujoco_rollout``: MuJoCo C's ``mujoco.rollout`` on the same model and controls, 1 thread and one per
  CPU core (CPU only).

``compile_s`` is wall time of lower + compile, ``compile_cpu_s`` its process CPU time (robust to other
load on the machine); ``load_average`` is the 1-minute load when the row was measured.

Runs unchanged on CPU and on a CUDA GPU; default batches are 1, 40 on CPU and 1, 40, 1024, 4096, 16384 on a
GPU (``--batches`` overrides). Timings are the best of ``--repeats`` runs after compilation.

    python -m experiments.bench_mjx [--batches 1 40] [--steps 200] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.mjx_import import mjx
from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld
from magic_jax import report

CPU_BATCHES = (1, 40)
GPU_BATCHES = (1, 40, 1024, 4096, 16384)


def _emit(**row):
    print(json.dumps(row), flush=True)


def _controls(batch: int, seed: int = 0) -> np.ndarray:
    """(batch, 8) wheel-speed commands: each world drives its own random arc (|track speed| <= 1 m/s)."""
    rng = np.random.default_rng(seed)
    lr = rng.uniform(-1.0, 1.0, (batch, 2)).astype(np.float32)
    return np.repeat(lr, 4, axis=1)


def _time(fn, args, repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    _time.compile_cpu_s = time.process_time() - c0
    jax.block_until_ready(compiled(*args))          # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def bench_mjx_physics(world: MjxTrackedWorld, batch: int, steps: int, repeats: int, common: dict):
    m, mx = world.mj_model, world.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    dx = mjx.put_data(m, d)
    ctrl = jnp.asarray(_controls(batch))

    def one(d, c):
        d = d.replace(ctrl=c)
        return jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=steps)[0].qpos

    if batch == 1:       # one world: no vmap (a batch axis of 1 costs MJX up to 2x on CPU)
        args, rollout = (dx, ctrl[0]), one
    else:
        args, rollout = (jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), dx), ctrl), \
            jax.vmap(one)

    compile_s, wall = _time(rollout, args, repeats)
    _emit(bench="mjx_physics", batch=batch, steps=steps, physics_steps_per_s=batch * steps / wall,
          wall_s=wall, compile_s=compile_s, compile_cpu_s=_time.compile_cpu_s, load_average=os.getloadavg()[0],
          **common)


def bench_mjx_world(world: MjxTrackedWorld, batch: int, steps: int, repeats: int, common: dict):
    n_ctrl = max(1, steps // world.substeps)
    p = world.default_params()          # shared by all worlds (in_axes None): the feature map is 1 MB
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    lr = _controls(batch)[:, [0, 4]]
    hw = world.ids.half_track_width
    u = jnp.asarray(np.stack([lr.mean(1), (lr[:, 1] - lr[:, 0]) / (2 * hw)], -1))
    state = jax.jit(jax.vmap(world.reset, in_axes=(None, 0)))(p, keys)

    def one(p, s, u):
        return jax.lax.scan(lambda s, _: (world.step(p, s, u), None), s, None, length=n_ctrl)[0].data.qpos

    if batch == 1:
        args, rollout = (p, jax.tree.map(lambda x: x[0], state), u[0]), one
    else:
        args, rollout = (p, state, u), jax.vmap(one, in_axes=(None, 0, 0))

    compile_s, wall = _time(rollout, args, repeats)
    physics = batch * n_ctrl * world.substeps
    _emit(bench="mjx_world", batch=batch, control_steps=n_ctrl, physics_steps=n_ctrl * world.substeps,
          physics_steps_per_s=physics / wall, control_steps_per_s=batch * n_ctrl / wall, wall_s=wall,
          compile_s=compile_s, compile_cpu_s=_time.compile_cpu_s, load_average=os.getloadavg()[0], **common)


def rollout_seconds(model: mujoco.MjModel, d: mujoco.MjData, ctrl: np.ndarray, nthread: int, repeats: int) -> float:
    """Best wall time of ``repeats`` calls of MuJoCo C's ``mujoco.rollout`` (float64) on ``model``: every world of
    ``ctrl`` (batch, steps, nu) starts from the state of ``d``, on ``nthread`` threads, after a warm-up call (thread
    pool start)."""
    from mujoco import rollout as mj_rollout

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, d, x0, spec)
    x0 = np.tile(x0, (ctrl.shape[0], 1))
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    mj_rollout.rollout(model, datas, x0, ctrl)                       # warm-up, thread pool start
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        mj_rollout.rollout(model, datas, x0, ctrl)
        best = min(best, time.perf_counter() - t0)
    return best


def bench_rollout(world: MjxTrackedWorld, batch: int, steps: int, repeats: int, nthread: int, common: dict):
    m = world.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    ctrl = np.repeat(_controls(batch).astype(np.float64)[:, None], steps, axis=1)
    best = rollout_seconds(m, d, ctrl, nthread, repeats)
    _emit(bench="mujoco_rollout", batch=batch, steps=steps, nthread=nthread,
          physics_steps_per_s=batch * steps / best, wall_s=best, load_average=os.getloadavg()[0], **common)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=200, help="physics steps per rollout")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-world", action="store_true", help="only the raw mjx.step rollout")
    args = ap.parse_args(argv)
    backend = jax.default_backend()
    batches = args.batches or (CPU_BATCHES if backend == "cpu" else GPU_BATCHES)
    world = MjxTrackedWorld(flat_scene(terrain_names=("concrete", "grass", "sand", "ice")))
    common = dict(backend=backend, device=report.device_description(), cpu_count=os.cpu_count(),
                  nv=int(world.mj_model.nv), ncontact_pairs=int(world.mj_model.npair),
                  timestep=float(world.mj_model.opt.timestep), jax=jax.__version__, mujoco=mujoco.__version__)
    for b in batches:
        bench_mjx_physics(world, b, args.steps, args.repeats, common)
        if not args.skip_world:
            bench_mjx_world(world, b, args.steps, args.repeats, common)
    cpu_common = dict(common, backend="cpu", device=f"cpu ({os.cpu_count()} cores)")
    for b in (CPU_BATCHES if args.batches is None else [x for x in batches if x <= 4096]):
        for nthread in sorted({1, os.cpu_count() or 1}):
            bench_rollout(world, b, args.steps, args.repeats, nthread, cpu_common)


if __name__ == "__main__":
    main()
