"""Closed loop as one `lax.scan` over time; Monte-Carlo as `vmap` over PRNG keys.

``rollout`` drives any world (the protocol of `envs.base`) with the controller of `magic_jax.control`
following a reference of `magic_jax.reference`. ``monte_carlo`` vmaps it over keys (start pose, noise, a
per-seed reference and an optional per-seed randomisation of the world, all drawn from the key), and
``divergence_record`` says which seeds went non-finite and where (``check_finite`` raises on it).
``run_monte_carlo`` is the one jitted closed loop every experiment uses.
"""
from __future__ import annotations

import os

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax.control import ControllerParams, control, init_controller
from magic_jax.sharding import shard_leading
from magic_jax.small_ops import small_ops_elementwise, straight_line
from magic_jax.metrics import (cumulative_error, position_rmse, velocity_rmse, velocity_rmse_angular,
                               velocity_rmse_linear)


@struct.dataclass
class Trajectory:
    """Per-step log of a closed-loop run (leading axis: time; after monte_carlo: seeds, time)."""

    pose: jnp.ndarray         # (T, 3)
    v: jnp.ndarray            # (T, n) measured velocity
    v_ref: jnp.ndarray        # (T, n)
    p_d: jnp.ndarray          # (T, 2)
    u: jnp.ndarray            # (T, m)
    s: jnp.ndarray            # (T, n)
    y: jnp.ndarray            # (T, n)
    theta: jnp.ndarray        # (T, k)
    Gamma: jnp.ndarray        # (T, k, k)
    phi: jnp.ndarray          # (T, n, m, k)
    phi_theta: jnp.ndarray    # (T, n, m)
    terrain: jnp.ndarray      # (T,)
    singular: jnp.ndarray     # (T,) bool
    saturated: jnp.ndarray    # (T,) bool
    gamma_bounded: jnp.ndarray  # (T,) bool


def rollout(world, world_params, ctrl_params: ControllerParams, reference, key, n_steps: int) -> Trajectory:
    """Run ``n_steps`` control periods from ``world.reset(world_params, key)``; pure and jit-able."""
    world_state = world.reset(world_params, key)
    obs0 = world.observe(world_params, world_state)
    carry0 = (world_state, init_controller(ctrl_params), reference.init(obs0.pose))
    dt = world.dt

    def step(carry, k):
        ws, cs, rs = carry
        obs = world.observe(world_params, ws)
        ref, rs = reference.step(rs, k, obs.pose, dt)
        u, cs, info = step_control(ctrl_params, cs, obs, ref)
        ws = step_world(world)(world_params, ws, u)
        out = Trajectory(pose=obs.pose, v=obs.v, v_ref=ref.v, p_d=ref.p_d, u=u, s=info.s, y=info.y,
                         theta=info.theta, Gamma=info.Gamma, phi=info.phi, phi_theta=info.phi_theta,
                         terrain=obs.terrain, singular=info.singular, saturated=info.saturated,
                         gamma_bounded=info.gamma_bounded)
        return (ws, cs, rs), out

    _, traj = jax.lax.scan(step, carry0, jnp.arange(n_steps))
    return traj


# The controller with its 2 x 2 to 4 x 4 products and solves (the adaptation law's) run as fused elementwise code
# instead of one matrix-multiply or LAPACK call per seed (`magic_jax.small_ops`): the same equations, rounded
# differently only by the order of the 2-4 terms of a sum.
fast_control = small_ops_elementwise(control)
# Opt-in: MAGIC_JAX_SMALL_OPS=1 (read at import; "0", the default, or "1") runs every closed loop's controller through
# it, and on a GPU an analytic world's step too (``step_world``). It stays off by default: with it
# on, make eval's summaries agree to 2.1e-5 relative except one adversarial sim-study run that float32 rounding tips
# into a lost track (BENCHMARKS.md), and the MJX runs where constant Phi loses control are as sensitive.
SMALL_OPS = os.environ.get("MAGIC_JAX_SMALL_OPS", "0")
if SMALL_OPS not in ("0", "1"):
    raise ValueError(f"MAGIC_JAX_SMALL_OPS must be 0 or 1, got {SMALL_OPS!r}")
step_control = fast_control if SMALL_OPS == "1" else control


def step_world(world):
    """The world's step as the closed loop runs it: through `magic_jax.small_ops` under MAGIC_JAX_SMALL_OPS=1 on a
    GPU (``small_ops.straight_line``) for a world that allows it (``elementwise_step``: the analytic worlds, whose
    2 x 2 products were one matrix-multiply kernel per RK4 stage there and whose substeps were a loop), else as
    written (the CPU, MJX)."""
    if SMALL_OPS == "1" and straight_line() and getattr(world, "elementwise_step", False):
        return small_ops_elementwise(world.step)
    return world.step


RANDOMIZE_STREAM = 0x5EED   # fold_in tag of the per-seed randomisation key (independent of reset and reference)


@struct.dataclass
class FixedReference:
    """``make_reference`` for a reference that is the same for every seed, held as a pytree: ``run_monte_carlo``
    passes it to the compiled closed loop as an argument, so runs of references with the same structure and
    shapes (the car's circle at each speed of its sweep) share one compilation. A closure over the reference
    (``lambda key: reference``) is part of the compiled program instead, one compilation per reference."""

    reference: Any

    def __call__(self, key):
        del key
        return self.reference


def reference_parts(make_reference):
    """(static, argument) of ``make_reference`` for a compiled closed loop: a ``FixedReference`` is passed to it as an
    argument and keyed by its class; any other maker is part of the program (keyed by itself; argument None)."""
    if isinstance(make_reference, FixedReference):
        return FixedReference, make_reference
    return make_reference, None


def reference_maker(static, argument):
    """The ``make_reference`` inside a compiled loop, from the ``reference_parts`` it was built from and called with."""
    return argument if static is FixedReference else static


def monte_carlo(world, world_params, ctrl_params: ControllerParams, make_reference: Callable[[jax.Array], Any],
                keys, n_steps: int, randomize: Callable | None = None) -> Trajectory:
    """vmap of ``rollout`` over keys; each key gives the start pose and noise (reset), ``make_reference(key)``
    and, with ``randomize``, this seed's world: ``randomize(world_params, key) -> world_params``, a pure function
    of the key (friction fields, sensor noise, faults: anything that is a leaf of the world's params). A
    ``randomize`` with a ``reference(reference, world_params, key)`` method also redraws the seed's reference
    (``seed_world_and_reference``).

    Where JAX sees several devices (GPUs, or CPU devices: ``MAGIC_JAX_CPU_DEVICES``, `magic_jax`) and they divide
    the number of keys, the runs are split over them (`magic_jax.sharding.shard_leading`); each seed's computation
    is unchanged.
    """
    keys = shard_leading(keys)
    return jax.vmap(lambda key: seeded_rollout(world, world_params, ctrl_params, make_reference, key, n_steps,
                                               randomize))(keys)


def seeded_rollout(world, world_params, ctrl_params: ControllerParams, make_reference: Callable[[jax.Array], Any],
                   key, n_steps: int, randomize: Callable | None = None) -> Trajectory:
    """One seed's run of ``monte_carlo``: the key gives the reset (start pose, noise), ``make_reference`` and the
    optional randomisation of the world, each from its own stream. Sweeps (`magic_jax.sweep`) run exactly this."""
    k_world, _ = jax.random.split(key)
    wp, reference = seed_world_and_reference(world_params, make_reference, key, randomize)
    return rollout(world, wp, ctrl_params, reference, k_world, n_steps)


def draws_apart(make_reference, randomize=None) -> bool:
    """Whether ``run_monte_carlo`` draws the seeds' references in a program of their own (``draw_references``):
    for a maker that says so (``draw_apart = True``: a random reference per seed, such as
    `experiments.harness.VelocityReferenceFn`), unless ``randomize`` redraws the reference from each seed's world
    (a ``reference`` method). Any other maker stays inside the closed loop. There a reference that does not depend
    on the key is a constant of the program, which XLA folds; the MJX car's closure reference rounds differently
    (float32, amplified by its ceiling runs) when it becomes an argument, so that is not done behind its back."""
    return bool(getattr(make_reference, "draw_apart", False)) and getattr(randomize, "reference", None) is None


def reference_key(key):
    """The key a seed's reference is drawn from (``make_reference(reference_key(key))``): the second half of
    ``split(key)``, independent of the reset's first half and of the randomisation's ``fold_in`` stream."""
    return jax.random.split(key)[1]


def draw_references(make_reference: Callable[[jax.Array], Any], keys):
    """Every seed's reference, ``make_reference(reference_key(key))`` for each of ``keys``, stacked on a leading
    axis: what ``seeded_rollout`` draws inside the loop, drawn beforehand (`run_monte_carlo`)."""
    return jax.vmap(lambda key: make_reference(reference_key(key)))(shard_leading(keys))


def drawn_reference_rollout(world, world_params, ctrl_params: ControllerParams, reference, key, n_steps: int,
                            randomize: Callable | None = None) -> Trajectory:
    """``seeded_rollout`` of the seed whose key is ``key``, with its reference already drawn (``draw_references``;
    only for a ``randomize`` without a ``reference`` method, which would redraw it from the seed's world)."""
    k_world, _ = jax.random.split(key)
    return rollout(world, seed_world(world_params, key, randomize), ctrl_params, reference, k_world, n_steps)


def seed_world(world_params, key, randomize: Callable | None = None):
    """The world params of the seed whose key is ``key``: ``randomize(world_params, fold_in(key, RANDOMIZE_STREAM))``,
    or ``world_params`` without a ``randomize``."""
    return world_params if randomize is None else randomize(world_params, jax.random.fold_in(key, RANDOMIZE_STREAM))


def seed_world_and_reference(world_params, make_reference: Callable[[jax.Array], Any], key,
                             randomize: Callable | None = None):
    """(world params, reference) of the seed whose key is ``key``, as ``seeded_rollout`` runs them: the world
    ``randomize(world_params, fold_in(key, RANDOMIZE_STREAM))`` (or ``world_params``) and the reference
    ``make_reference(k_ref)``, k_ref the second half of ``split(key)``; a ``randomize`` with a
    ``reference(reference, world_params, key)`` method then redraws that reference from the seed's (randomised)
    world params and k_ref, so the reference's per-seed quantities can be drawn from ranges that are leaves of the
    world params (and swept like them)."""
    k_ref = reference_key(key)
    wp = seed_world(world_params, key, randomize)
    reference = make_reference(k_ref)
    retime = getattr(randomize, "reference", None)
    if retime is not None:
        reference = retime(reference, wp, k_ref)
    return wp, reference


def trajectory_metrics(traj: Trajectory, dt: float) -> dict:
    """Per-seed metrics of a (seeds, T, ...) trajectory: position RMSE [m], the linear [m/s] and angular [rad/s]
    velocity RMSE (as the paper's tables), the combined velocity RMSE (m/s and rad/s in one norm, kept for
    older reports) and the cumulative error."""
    return {"position_rmse": position_rmse(traj.pose[..., :2], traj.p_d),
            "velocity_rmse_linear": velocity_rmse_linear(traj.v, traj.v_ref),
            "velocity_rmse_angular": velocity_rmse_angular(traj.v, traj.v_ref),
            "velocity_rmse": velocity_rmse(traj.v, traj.v_ref),
            "cumulative_error": cumulative_error(traj.v, traj.v_ref, dt)}


FINITE_FIELDS = ("pose", "v", "u", "theta", "Gamma")   # the logged values whose NaN/inf marks a run as diverged


def first_nonfinite_steps(traj: Trajectory) -> np.ndarray:
    """Per run, the first step where any of ``FINITE_FIELDS`` is NaN or inf, else -1; (seeds,) for a
    (seeds, T, ...) trajectory, (1,) for a single run's (T, ...)."""
    batched = np.asarray(traj.pose).ndim == 3
    bad_any = None
    for name in FINITE_FIELDS:
        x = np.asarray(getattr(traj, name))
        x = x if batched else x[None]
        x = x.reshape(x.shape[0], x.shape[1], -1)
        bad = ~np.isfinite(x).all(axis=-1)
        bad_any = bad if bad_any is None else bad_any | bad
    return np.where(bad_any.any(axis=1), np.argmax(bad_any, axis=1), -1)


def divergence_record(traj: Trajectory, seeds=None) -> dict:
    """Which runs went non-finite: ``{n_seeds, n_finite, diverged_seeds: [{seed, step}]}`` with ``step`` the
    first non-finite step of that seed (``seeds`` names the runs; default 0, 1, ...). Seeds are independent under
    vmap, so the others' values are untouched; summaries record this beside statistics over the finite runs."""
    first = first_nonfinite_steps(traj)
    seeds = np.arange(first.shape[0]) if seeds is None else np.asarray(seeds)
    if seeds.shape[0] != first.shape[0]:
        raise ValueError(f"seeds names {seeds.shape[0]} runs but the trajectory holds {first.shape[0]}")
    rows = np.flatnonzero(first >= 0)
    return {"n_seeds": int(first.shape[0]), "n_finite": int(first.shape[0] - rows.size),
            "diverged_seeds": [{"seed": int(seeds[r]), "step": int(first[r])} for r in rows]}


def check_finite(traj: Trajectory, seeds=None) -> None:
    """Raise FloatingPointError naming the seeds and first steps where any logged value is NaN or inf."""
    rec = divergence_record(traj, seeds)
    bad = rec["diverged_seeds"]
    if bad:
        where = ", ".join(f"seed {b['seed']} at step {b['step']}" for b in bad[:10])
        more = f" (and {len(bad) - 10} more)" if len(bad) > 10 else ""
        raise FloatingPointError(f"rollout produced NaN/inf in {len(bad)} of {rec['n_seeds']} runs: {where}{more}")


def validate_rollout_inputs(world, world_params, ctrl_params: ControllerParams, reference, keys,
                            n_steps: int):
    """Raise ``ValueError`` naming the field for bad closed-loop inputs, before anything is traced.

    Checks the controller (gains, shapes, law), the world's parameters (``world.validate_params`` when the
    world has one), ``n_steps``, that the
    controller's dt is the world's control period, that ``keys`` is a batch of PRNG keys, and the reference.
    Returns ``keys`` as an array. Every entry point that runs closed loops (``run_monte_carlo`` and the
    experiments) calls it; a sweep checks its points' own parts with ``validate_run``.
    """
    from magic_jax.validation import validate_reference

    validate_run(world, world_params, ctrl_params)
    if int(n_steps) < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    keys = check_keys(keys)
    validate_reference(reference)
    return keys


def validate_run(world, world_params, ctrl_params: ControllerParams, check_world: bool = True) -> None:
    """The part of ``validate_rollout_inputs`` that belongs to one (world params, controller) pair: the controller,
    the world's parameters (unless ``check_world=False``) and that the controller's dt is the world's control period.
    A sweep checks its shared parts (keys, reference, ``n_steps``) once and this for every point."""
    from magic_jax.validation import validate_controller

    validate_controller(ctrl_params)
    if check_world and hasattr(world, "validate_params"):
        world.validate_params(world_params)
    if not np.isclose(float(ctrl_params.dt), float(world.dt), rtol=1e-6, atol=0.0):
        raise ValueError(f"controller dt ({float(ctrl_params.dt)}) must equal the world's control period ({world.dt})")


def check_keys(keys):
    """``keys`` as an array, or ``ValueError`` unless it is a non-empty batch of PRNG keys."""
    keys = jnp.asarray(keys)
    typed = jnp.issubdtype(keys.dtype, jax.dtypes.prng_key)
    raw = not typed and keys.dtype == jnp.uint32 and keys.ndim == 2 and keys.shape[-1] == 2
    if not ((typed and keys.ndim == 1) or raw):
        raise ValueError(f"keys must be a batch of PRNG keys (jax.random.split(key, n)), got shape {keys.shape}"
                         f" and dtype {keys.dtype}")
    if keys.shape[0] < 1:
        raise ValueError("keys must hold at least one PRNG key")
    return keys


def run_monte_carlo(world, world_params, ctrl_params: ControllerParams, make_reference, keys, n_steps: int,
                    check: bool = True, randomize: Callable | None = None) -> Trajectory:
    """Validate the inputs, run ``monte_carlo`` under jit, and (if ``check``) fail loudly on NaN/inf.

    This is the entry point for users and for every experiment, analytic or MJX: bad gains or parameters
    raise ``ValueError`` naming the field before anything is traced (``validate_rollout_inputs``; a drawn
    reference's values are checked once drawn, before the loop runs). For a maker with ``draw_apart = True`` the
    seeds' references are drawn first, in a program of their own (``draw_references``, see ``draws_apart``);
    otherwise they are drawn inside the loop (``monte_carlo``; a ``FixedReference`` is passed as an argument).
    Either way each run is ``seeded_rollout``'s. Compiled closed loops are
    kept in one cache keyed by (world, randomize, n_steps, the params' classes; and the reference maker where it
    is drawn inside), so calls that differ only in gains, bases, keys or the reference's values reuse them.
    """
    keys = check_keys(keys)
    classes = node_classes((world_params, ctrl_params))
    if draws_apart(make_reference, randomize):
        # The seeds' references, drawn in a program of their own that every controller run on these keys shares;
        # the closed loop then compiles only the runs (a quarter fewer fusions). Same values as drawn inside it.
        keys = validate_rollout_inputs(world, world_params, ctrl_params, None, keys, n_steps)
        references, first = jitted_draw_references(make_reference)(keys)
        from magic_jax.validation import validate_reference

        validate_reference(first)     # the first seed's, as the other path checks make_reference(keys[0])
        traj = _jitted_drawn_monte_carlo(world, randomize, int(n_steps), classes)(
            world_params, ctrl_params, keys, references)
    else:
        keys = validate_rollout_inputs(world, world_params, ctrl_params, make_reference(keys[0]), keys, n_steps)
        static, argument = reference_parts(make_reference)
        traj = _jitted_monte_carlo(world, static, randomize, int(n_steps), classes)(
            world_params, ctrl_params, keys, argument)
    if check:
        check_finite(traj)
    return traj


_CACHE: dict = {}
CACHE_SIZE = 128   # jitted closed loops and reference draws kept (the least recently used dropped first)


def _cached_jit(key, build):
    """The jitted function kept under ``key`` in ``_CACHE``, ``build()`` on a miss. A bounded cache: past
    ``CACHE_SIZE`` functions the least recently used goes (with its compilations), so a long session that makes new
    reference makers or worlds does not grow without end; ``make eval`` keeps far fewer."""
    try:
        fn = _CACHE.pop(key)
    except KeyError:
        fn = build()
    _CACHE[key] = fn
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    return fn


def node_classes(tree) -> tuple:
    """The classes of every node of ``tree``'s structure, in order. JAX's treedef equality does not tell a flax
    dataclass from a subclass with the same fields (JAX 0.10.2: ``jax.tree.structure(A(x)) ==
    jax.tree.structure(B(x))`` for ``class B(A)``, although their hashes differ), so a jitted function's cache can,
    rarely, hand the program traced for one such class to the other (a control law whose subclass changes a method
    only: seen as a flaky test). Keying each compiled loop by these classes too gives every set of classes its own
    jitted function."""
    out = []

    def walk(t):
        data = t.node_data()
        if data is not None:
            out.append(data[0])
        for c in t.children():
            walk(c)

    walk(jax.tree.structure(tree))
    return tuple(out)


def _jitted_monte_carlo(world, static_reference, randomize, n_steps, classes):
    """The compiled closed loop of ``run_monte_carlo``, called as (world params, controller params, keys, the
    reference argument); ``static_reference`` and that argument come from `reference_parts`, ``classes`` from
    `node_classes` of the params."""
    def loop(wp, cp, keys, ref):
        return monte_carlo(world, wp, cp, reference_maker(static_reference, ref), keys, n_steps, randomize)

    return _cached_jit((world, static_reference, randomize, n_steps, classes), lambda: jax.jit(loop))


def drawn_monte_carlo(world, world_params, ctrl_params: ControllerParams, references, keys, n_steps: int,
                      randomize: Callable | None = None) -> Trajectory:
    """``monte_carlo`` with the seeds' references drawn beforehand (``draw_references(make_reference, keys)``, one
    per key on the leading axis): each run is ``drawn_reference_rollout``, the same run as ``seeded_rollout``."""
    keys = shard_leading(keys)
    references = jax.tree.map(shard_leading, references)
    return jax.vmap(lambda key, reference: drawn_reference_rollout(world, world_params, ctrl_params, reference, key,
                                                                   n_steps, randomize))(keys, references)


def jitted_draw_references(make_reference):
    """(``draw_references`` of ``make_reference``, the first seed's reference), compiled once per maker (and batch
    of keys; kept in the bounded cache of ``_cached_jit``); the first is what ``run_monte_carlo`` validates, and
    `magic_jax.sweep` and `experiments.profile_compile` use it too (hence public)."""
    def draw(keys):
        references = draw_references(make_reference, keys)
        return references, jax.tree.map(lambda x: x[0], references)

    return _cached_jit(("draw", make_reference), lambda: jax.jit(draw))


def _jitted_drawn_monte_carlo(world, randomize, n_steps, classes):
    """The compiled closed loop of ``run_monte_carlo`` for references drawn beforehand, called as (world params,
    controller params, keys, references); one per (world, randomize, n_steps, classes), whatever drew them."""
    def loop(wp, cp, keys, references):
        return drawn_monte_carlo(world, wp, cp, references, keys, n_steps, randomize)

    return _cached_jit(("drawn", world, randomize, n_steps, classes), lambda: jax.jit(loop))


def gain_sweep(world, world_params, ctrl_params_batch: ControllerParams, make_reference, keys, n_steps: int,
               ) -> Trajectory:
    """Monte-Carlo for every controller in a batched ControllerParams (leading axis: sweep) in one call.

    Build the batch with ``stack_params([...])``; the result has axes (sweep, seed, time, ...).
    """
    return jax.vmap(lambda cp: monte_carlo(world, world_params, cp, make_reference, keys, n_steps))(ctrl_params_batch)


def stack_params(params_list):
    """Stack pytrees with identical structure (e.g. ControllerParams differing in gains) along a new axis 0."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *params_list)
