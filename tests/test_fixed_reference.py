"""magic_jax.rollout.FixedReference: the reference as an argument of the compiled closed loop (one compilation for
every reference of the same shapes), the same runs as the reference baked into the loop to float32 rounding, and
sweeps that take it too."""
import jax
import jax.numpy as jnp
import numpy as np

from magic_jax import rollout
from magic_jax.reference import VelocityReference
from magic_jax.rollout import FixedReference, run_monte_carlo
from magic_jax.sweep import run_sweep
from tests.helpers import world_and_controller

T = 60


def _reference(speed):
    t = jnp.arange(T, dtype=jnp.float32) * 0.05
    v = jnp.stack([speed + 0.2 * jnp.sin(0.9 * t), 0.3 * jnp.cos(0.6 * t)], -1)
    v_dot = jnp.stack([0.18 * jnp.cos(0.9 * t), -0.18 * jnp.sin(0.6 * t)], -1)
    return VelocityReference(v=v, v_dot=v_dot)


def test_references_of_one_shape_share_one_compilation_and_match_the_closure():
    world, wp, cp = world_and_controller()
    keys = jax.random.split(jax.random.key(4), 3)

    def fixed_loops():
        return [f for k, f in rollout._CACHE.items() if k[:4] == (world, FixedReference, None, T)]

    for f in fixed_loops():
        f.clear_cache()
    runs = {}
    for speed in (0.4, 0.7, 1.0):
        ref = _reference(speed)
        fixed = run_monte_carlo(world, wp, cp, FixedReference(ref), keys, T)
        baked = run_monte_carlo(world, wp, cp, lambda key, ref=ref: ref, keys, T)
        for a, b in zip(jax.tree.leaves(fixed), jax.tree.leaves(baked)):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * (1.0 + np.abs(b).max()))
        runs[speed] = np.asarray(fixed.v)
    (loop,) = fixed_loops()
    assert loop._cache_size() == 1                  # three references, one compile
    assert not np.allclose(runs[0.4], runs[1.0])                                   # and they did run apart


def test_a_sweep_takes_a_fixed_reference_as_its_run_does():
    world, wp, _ = world_and_controller()
    keys = jax.random.split(jax.random.key(5), 2)
    make_ref = FixedReference(_reference(0.6))
    cps = [world_and_controller(R=r)[2] for r in (0.5, 20.0)]

    def metrics(traj):
        return {"v_err": jnp.sum((traj.v - traj.v_ref) ** 2, axis=(-2, -1))}

    swept, _ = run_sweep(world, wp, cps, make_ref, keys, T, metrics, chunk_points=0)
    for i, c in enumerate(cps):
        alone = jax.jit(metrics)(run_monte_carlo(world, wp, c, make_ref, keys, T))
        np.testing.assert_array_equal(swept["v_err"][i], np.asarray(alone["v_err"]))
    assert not np.allclose(swept["v_err"][0], swept["v_err"][1])


def test_a_law_subclass_with_the_same_fields_gets_its_own_compiled_loop():
    """JAX's treedef equality does not tell a flax dataclass from a subclass with the same fields, so the compiled
    loops are keyed by the params' node classes too (`magic_jax.rollout.node_classes`): the flipped-sign law of
    tests/test_ackermann.py and the law it flips never share a jitted function (that sharing once made the
    flipped law's run return the derived law's numbers)."""
    from tests.test_ackermann import FlippedLateralLaw

    from magic_jax.ackermann import CarParams, lateral_law

    law = lateral_law(CarParams(), 0.9)
    flipped = FlippedLateralLaw(**{f: getattr(law, f) for f in law.__dataclass_fields__})
    assert jax.tree.structure(law) == jax.tree.structure(flipped)     # what JAX's treedefs say (the reason)
    a, b = rollout.node_classes(law), rollout.node_classes(flipped)
    assert a != b and type(law) in a and FlippedLateralLaw in b
    world, _, _ = world_and_controller()
    assert (rollout._jitted_monte_carlo(world, FixedReference, None, T, a)
            is not rollout._jitted_monte_carlo(world, FixedReference, None, T, b))
