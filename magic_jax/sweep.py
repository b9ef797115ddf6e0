"""Sweeps: many closed-loop configurations x seeds, in bounded memory, sharded over the local devices.

A sweep is a list of points (one ControllerParams and one world params pytree each, same structure) crossed with
the same seeds. Every run is ``magic_jax.rollout.seeded_rollout``, the run of ``monte_carlo``, so a sweep point
gives what that configuration gives when run alone. Only per-run metrics (``metric_fn(traj) -> {name: scalar}``)
leave the device; trajectories stay inside the jitted call.

Layout of one call (a chunk of ``chunk_points`` points): the flattened (points x seeds) run axis, padded to a
multiple of the device count, is sharded over a 1-D mesh of all local devices (``NamedSharding``); every run
gathers its point's parameters (only the leaves that differ between points are stacked) and its seed's key, and
``vmap`` runs them. Every chunk has the same shapes (the last is padded with copies of its last point), so a sweep
compiles once. Chunk size comes from a memory budget (the trajectory bytes of one run, from ``jax.eval_shape``,
times a safety factor). Finished chunks can be written to a ``SweepStore`` as they finish (atomically); a rerun
with the same fingerprint skips them.

Multi-host runs use the same code: start every process with ``jax.distributed.initialize()``, and the mesh spans
``jax.devices()`` of all hosts (see README, "Sweeps").
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from magic_jax.report import atomic_write_bytes
from magic_jax.rollout import node_classes, reference_maker, reference_parts, seeded_rollout
from magic_jax.sharding import AXIS, device_mesh

TRAJECTORY_MEMORY_FACTOR = 3.0   # live bytes per run over its trajectory's bytes (carries, gradients-free temporaries)
# On several CPU devices (MAGIC_JAX_CPU_DEVICES, `magic_jax`), automatic chunks hold at most this many runs per device:
# a closed-loop step's intermediates (the DNN basis's 2 x 200 hidden units per run, the features, the adaptation's
# matrices) then stay in a core's cache. Measured on the 2-core CPU, 2 devices, the bench's DNN-Phi sweep: 4.9e5
# closed-loop steps/s at 120 runs per device, 3.3e5 at 1 280 (the 2 GiB budget's chunk); BENCHMARKS.md, Sweeps.
# On one CPU device the largest chunk is fastest (its matmuls use every core), so the cap applies only to several.
CPU_RUNS_PER_DEVICE = 128


# ------------------------------------------------------------------------------------------- batching

def _leaves_equal(a, b) -> bool:
    if a is b:          # points built with .replace share their unswept leaves: no copy to the host to compare
        return True
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=True))


def _is_bool(x) -> bool:
    return x.dtype == bool if hasattr(x, "dtype") else isinstance(x, bool)


def stack_points(trees: Sequence[Any], what: str = "params"):
    """(stacked, batched): one pytree whose leaves that differ between ``trees`` are stacked on a new axis 0, and a
    matching pytree of bools saying which leaves are stacked. ValueError if the structures or shapes differ."""
    trees = list(trees)
    if not trees:
        raise ValueError(f"a sweep needs at least one point ({what})")
    flat = [jax.tree.flatten(t) for t in trees] if any(t is not trees[0] for t in trees) else [jax.tree.flatten(trees[0])]
    structs = [s for _, s in flat]
    if any(s != structs[0] for s in structs[1:]):
        i = next(i for i, s in enumerate(structs) if s != structs[0])
        raise ValueError(f"sweep point {i}'s {what} have another structure than point 0's (a swept value changes "
                         f"what the closed loop is, not just its numbers)")
    leaves, batched = [], []
    for col in zip(*[lv for lv, _ in flat]):
        shapes = {np.shape(x) for x in col}
        if len(shapes) > 1:
            raise ValueError(f"sweep points' {what} differ in a leaf's shape ({sorted(shapes)}): that value cannot "
                             f"be swept in one compiled loop")
        if len({_is_bool(x) for x in col}) > 1:    # stacking would turn the booleans into numbers
            raise ValueError(f"sweep points' {what} mix booleans and numbers in one leaf")
        same = all(_leaves_equal(col[0], x) for x in col[1:])
        try:
            leaves.append(jnp.asarray(col[0]) if same else jnp.stack([jnp.asarray(x) for x in col]))
        except TypeError as e:
            raise ValueError(f"sweep points' {what} hold a leaf that is not an array: {e}") from None
        batched.append(not same)
    return jax.tree.unflatten(structs[0], leaves), jax.tree.unflatten(structs[0], batched)


def _take(tree, batched, i):
    return jax.tree.map(lambda a, b: a[i] if b else a, tree, batched)


def _pad_points(tree, batched, n_points: int, chunk_points: int, start: int):
    """The chunk [start, start + chunk_points) of a stacked tree, padded with copies of its last point."""
    idx = np.minimum(np.arange(start, start + chunk_points), n_points - 1)
    return jax.tree.map(lambda a, b: a[idx] if b else a, tree, batched)


# ------------------------------------------------------------------------------------------ the call

_RUN_BYTES: dict = {}


def _shapes(tree):
    return jax.tree.structure(tree), tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__)))
                                           for x in jax.tree.leaves(tree))


def run_bytes(world, world_params, ctrl_params, make_reference, n_steps: int) -> int:
    """Bytes of one run's trajectory (``jax.eval_shape``, nothing runs; kept per world, reference maker, n_steps and
    the params' shapes, so a repeated sweep does not trace the loop again)."""
    try:
        cache_key = (world, make_reference, int(n_steps), _shapes(world_params), _shapes(ctrl_params))
        if cache_key in _RUN_BYTES:
            return _RUN_BYTES[cache_key]
    except TypeError:   # unhashable world or reference maker
        cache_key = None
    out = _run_bytes(world, world_params, ctrl_params, make_reference, n_steps)
    if cache_key is not None:
        _RUN_BYTES[cache_key] = out
    return out


def _run_bytes(world, world_params, ctrl_params, make_reference, n_steps: int) -> int:
    key = jax.random.key(0)
    out = jax.eval_shape(lambda: seeded_rollout(world, world_params, ctrl_params, make_reference, key, n_steps))
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(out)))


default_mesh = device_mesh   # 1-D mesh over every device JAX sees (`magic_jax.sharding`), all hosts included


_CHUNK_CACHE: dict = {}
CHUNK_CACHE_SIZE = 32   # jitted chunk functions kept (oldest dropped first)


def _chunk_fn(world, make_reference, n_steps, metric_fn, randomize, cp_batched, wp_batched, mesh):
    """The jitted call of one chunk, and the runs sharding. Kept in a cache keyed by everything the traced function
    depends on besides its arguments' shapes (world, reference maker, n_steps, metric_fn, randomize, which leaves
    are swept, mesh), so repeated sweeps and every chunk of one reuse one compilation per shape."""
    key = (world, make_reference, n_steps, metric_fn, randomize, jax.tree.structure(cp_batched),
           tuple(jax.tree.leaves(cp_batched)), jax.tree.structure(wp_batched), tuple(jax.tree.leaves(wp_batched)),
           node_classes((cp_batched, wp_batched)), mesh)   # treedef equality ignores dataclass subclasses
    try:
        hit = _CHUNK_CACHE.pop(key)
    except TypeError:      # an unhashable part (e.g. a make_reference object without __hash__): no caching
        return _make_chunk_fn(world, make_reference, n_steps, metric_fn, randomize, cp_batched, wp_batched, mesh)
    except KeyError:
        hit = _make_chunk_fn(world, make_reference, n_steps, metric_fn, randomize, cp_batched, wp_batched, mesh)
    _CHUNK_CACHE[key] = hit
    while len(_CHUNK_CACHE) > CHUNK_CACHE_SIZE:
        _CHUNK_CACHE.pop(next(iter(_CHUNK_CACHE)))
    return hit


def _make_chunk_fn(world, make_reference, n_steps, metric_fn, randomize, cp_batched, wp_batched, mesh):
    """``make_reference`` is the static part of `magic_jax.rollout.reference_parts`; the call's ``ref`` its
    argument."""
    runs = NamedSharding(mesh, PartitionSpec(AXIS))

    def call(wp, cp, keys, point_idx, seed_idx, ref):
        make_ref = reference_maker(make_reference, ref)

        def one(i, j):
            traj = seeded_rollout(world, _take(wp, wp_batched, i), _take(cp, cp_batched, i), make_ref,
                                  keys[j], n_steps, randomize)
            return metric_fn(traj)

        return jax.vmap(one)(point_idx, seed_idx)

    return jax.jit(call, out_shardings=runs), runs


def _validate_points(world, wp_list, cp_list, reference0, keys, n_steps) -> None:
    """``validate_rollout_inputs`` for a sweep: the keys, the reference and n_steps are the same for every point, and
    points usually share one world params object, so each is checked once; every point's controller and world
    against each other (`magic_jax.rollout.validate_run`). A ValueError names the point."""
    from magic_jax.rollout import validate_rollout_inputs, validate_run

    checked_worlds = set()
    for i, (wp, cp) in enumerate(zip(wp_list, cp_list)):
        try:
            if i == 0:
                validate_rollout_inputs(world, wp, cp, reference0, keys, n_steps)
            else:
                validate_run(world, wp, cp, check_world=id(wp) not in checked_worlds)
        except ValueError as e:
            raise ValueError(f"sweep point {i}: {e}") from None
        checked_worlds.add(id(wp))


def _first_reference(make_reference, keys):
    """The first seed's reference as its closed loop draws it, ``make_reference(reference_key(keys[0]))``, which
    the sweep validates: from a compiled draw kept per maker (`magic_jax.rollout.draw_references`; drawn eagerly, a
    scanned reference dispatched its scan op by op on every sweep, 0.12-0.15 s on the 2-core CPU, 0.5 ms compiled),
    or eagerly for a maker that cannot be a cache key or a reference that cannot be a compiled output."""
    from magic_jax.rollout import jitted_draw_references, reference_key

    try:
        return jitted_draw_references(make_reference)(keys[:1])[1]
    except TypeError:      # an unhashable maker, or a reference with a leaf that is not an array
        return make_reference(reference_key(keys[0]))


def _to_host(tree):
    """NumPy copies of (possibly multi-process) sharded arrays: every process gets the whole result."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def fingerprint(*parts) -> str:
    """sha256 (16 hex) of a JSON rendering of ``parts``: what a resumed sweep must match."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class SweepStore:
    """Finished chunks of one sweep in ``directory`` (``chunk_00000.npz`` ..., written atomically), tied to a
    fingerprint of the sweep (``manifest.json``): a directory that holds another sweep is refused."""

    def __init__(self, directory: str, fingerprint: str):
        self.directory, self.fingerprint = directory, fingerprint
        os.makedirs(directory, exist_ok=True)
        manifest = os.path.join(directory, "manifest.json")
        if os.path.exists(manifest):
            with open(manifest) as f:
                old = json.load(f).get("fingerprint")
            if old != fingerprint:
                raise ValueError(f"{directory} holds chunks of another sweep (fingerprint {old}, this one "
                                 f"{fingerprint}); give the sweep another name or delete that folder")
        else:
            atomic_write_bytes(manifest, json.dumps({"fingerprint": fingerprint}).encode())

    def _path(self, i: int) -> str:
        return os.path.join(self.directory, f"chunk_{i:05d}.npz")

    def load(self, i: int):
        path = self._path(i)
        if not os.path.exists(path):
            return None
        import zipfile

        try:
            with np.load(path, allow_pickle=False) as z:    # never unpickles: a chunk is plain arrays
                return {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, AttributeError, zipfile.BadZipFile) as e:
            from magic_jax.validation import load_error_reason

            raise ValueError(f"sweep chunk {path} is refused: {load_error_reason(e)}; delete it to recompute "
                             f"that chunk") from None

    def save(self, i: int, metrics: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **metrics)
        atomic_write_bytes(self._path(i), buf.getvalue())


def run_sweep(world, world_params, ctrl_params: Sequence[Any], make_reference, keys, n_steps: int,
              metric_fn: Callable, *, randomize: Callable | None = None, chunk_points: int | None = None,
              memory_budget_bytes: float = 2**30, mesh: Mesh | None = None, store: SweepStore | None = None,
              progress: Callable | None = None) -> tuple[dict, dict]:
    """Per-run metrics {name: (points, seeds)} of every point of ``ctrl_params`` (a list, one per point) on
    ``world_params`` (one pytree for all points, or a list with one per point) over ``keys``.

    ``chunk_points``: points per jitted call; None chooses it from ``memory_budget_bytes`` (and, on several CPU
    devices, at most ``CPU_RUNS_PER_DEVICE`` runs per device); 0 runs every point in one call and raises ValueError
    if that does not fit the budget. ``progress(done_runs, total_runs, info)`` is
    called after every chunk. Returns (metrics, timing): timing holds wall and compute seconds, the first call's
    seconds (compile included), chunking and run counts.
    """
    from magic_jax.rollout import check_keys

    ctrl_params = list(ctrl_params)
    n_points = len(ctrl_params)
    wp_list = list(world_params) if isinstance(world_params, (list, tuple)) else [world_params] * n_points
    if len(wp_list) != n_points:
        raise ValueError(f"world_params has {len(wp_list)} points but ctrl_params has {n_points}")
    keys = check_keys(keys)
    n_seeds = int(keys.shape[0])
    reference0 = _first_reference(make_reference, keys)
    try:
        cp_stack, cp_batched = stack_points(ctrl_params, "controller params")
        wp_stack, wp_batched = stack_points(wp_list, "world params")
    except ValueError:
        # Points that cannot be stacked: check them as given, which names the point and the field where one is bad
        _validate_points(world, wp_list, ctrl_params, reference0, keys, n_steps)
        raise
    # Every point's controller is checked from one host copy of the stacked points (a copy per leaf, not per leaf and
    # point: on a 1,000-point sweep the per-point copies and checks took longer than the runs on a GPU). These are
    # the values the closed loop runs with: without x64 a float64 value is checked as the float32 it becomes.
    host_cp = jax.tree.map(np.asarray, cp_stack)
    _validate_points(world, wp_list, [_take(host_cp, cp_batched, i) for i in range(n_points)], reference0, keys,
                     n_steps)
    mesh = default_mesh() if mesh is None else mesh
    n_dev = int(mesh.devices.size)

    per_run = run_bytes(world, wp_list[0], ctrl_params[0], make_reference, n_steps) * TRAJECTORY_MEMORY_FACTOR
    fit = int(memory_budget_bytes // max(per_run * n_seeds, 1.0))
    if chunk_points is None:
        if fit < 1:
            raise ValueError(f"one point's {n_seeds} runs need about {per_run * n_seeds / 2**20:.0f} MiB, more than "
                             f"the memory budget of {memory_budget_bytes / 2**20:.0f} MiB; raise the budget or use "
                             f"fewer seeds")
        chunk_points = min(n_points, fit)
        if n_dev > 1 and all(d.platform == "cpu" for d in mesh.devices.flat):
            chunk_points = min(chunk_points, max(1, CPU_RUNS_PER_DEVICE * n_dev // n_seeds))
    elif chunk_points == 0:
        if fit < n_points:
            raise ValueError(f"{n_points} points x {n_seeds} seeds in one call need about "
                             f"{per_run * n_seeds * n_points / 2**20:.0f} MiB, more than the memory budget of "
                             f"{memory_budget_bytes / 2**20:.0f} MiB; let the sweep chunk (chunk_points None) or "
                             f"raise the budget")
        chunk_points = n_points
    elif chunk_points < 0:
        raise ValueError(f"chunk_points must be None (auto), 0 (one call) or > 0, got {chunk_points}")
    chunk_points = min(int(chunk_points), n_points)
    n_chunks = -(-n_points // chunk_points)

    runs_per_chunk = chunk_points * n_seeds
    padded = -(-runs_per_chunk // n_dev) * n_dev
    flat = np.arange(padded) % runs_per_chunk
    static_ref, ref_arg = reference_parts(make_reference)   # a FixedReference is an argument of the compiled call
    call, runs_sharding = _chunk_fn(world, static_ref, int(n_steps), metric_fn, randomize, cp_batched, wp_batched, mesh)
    point_idx = jax.device_put(jnp.asarray(flat // n_seeds, jnp.int32), runs_sharding)
    seed_idx = jax.device_put(jnp.asarray(flat % n_seeds, jnp.int32), runs_sharding)

    results: list = [None] * n_chunks
    t_start, t_compute, first_call_s, computed = time.perf_counter(), 0.0, None, 0
    for c in range(n_chunks):
        start = c * chunk_points
        n_here = min(chunk_points, n_points - start)
        got = store.load(c) if store is not None else None
        if got is None:
            t0 = time.perf_counter()
            cp_c = _pad_points(cp_stack, cp_batched, n_points, chunk_points, start)
            wp_c = _pad_points(wp_stack, wp_batched, n_points, chunk_points, start)
            out = _to_host(call(wp_c, cp_c, keys, point_idx, seed_idx, ref_arg))
            got = {k: v[:runs_per_chunk].reshape(chunk_points, n_seeds)[:n_here] for k, v in out.items()}
            dt_c = time.perf_counter() - t0
            first_call_s = dt_c if first_call_s is None else first_call_s
            t_compute += dt_c
            computed += 1
            if store is not None:
                store.save(c, got)
        results[c] = got
        if progress is not None:
            progress(min((c + 1) * chunk_points, n_points) * n_seeds, n_points * n_seeds,
                     {"chunk": c + 1, "chunks": n_chunks})
    metrics = {k: np.concatenate([r[k] for r in results], axis=0) for k in results[0]}
    timing = {"wall_s": time.perf_counter() - t_start, "compute_s": t_compute,
                          "first_call_s": first_call_s, "chunks": n_chunks, "chunks_computed": computed,
                          "chunk_points": chunk_points, "devices": n_dev,
                          "run_bytes_estimate": per_run, "runs": n_points * n_seeds,
                          "closed_loop_steps": n_points * n_seeds * int(n_steps)}
    return metrics, timing
