"""magic_jax.small_ops: tiny products, LU and triangular solves rewritten elementwise give lax's results."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from magic_jax.small_ops import (dot_general_elementwise, lu_unrolled, small_ops_elementwise,
                                 triangular_solve_unrolled)


def test_lu_matches_lax_including_pivots():
    mats = [jax.random.normal(jax.random.key(n), (16, n, n)) for n in (1, 2, 3, 4)]

    def both(mats):
        return [(jax.vmap(jax.lax.linalg.lu)(a), lu_unrolled(a, jnp.int32, jnp.int32)) for a in mats]

    for (lu, piv, perm), (lu2, piv2, perm2) in jax.jit(both)(mats):
        np.testing.assert_array_equal(piv2, piv)
        np.testing.assert_array_equal(perm2, perm)
        np.testing.assert_allclose(lu2, lu, rtol=1e-5, atol=1e-5)


def test_triangular_solve_matches_lax():
    a = jnp.eye(3) * 2 + 0.3 * jax.random.normal(jax.random.key(0), (3, 3))
    b = jax.random.normal(jax.random.key(1), (3, 3))
    combos = list(itertools.product((True, False), repeat=4))

    def both(a, b):
        out = []
        for left_side, lower, transpose_a, unit_diagonal in combos:
            kw = dict(left_side=left_side, lower=lower, transpose_a=transpose_a, conjugate_a=False,
                      unit_diagonal=unit_diagonal)
            out.append((triangular_solve_unrolled(a, b, **kw), lax.linalg.triangular_solve(a, b, **kw)))
        return out

    for combo, (got, ref) in zip(combos, jax.jit(both)(a, b)):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6, err_msg=str(combo))


def test_dot_general_elementwise_layout():
    x = jax.random.normal(jax.random.key(0), (3, 2, 4))
    y = jax.random.normal(jax.random.key(1), (3, 4, 5))
    dn = (((2,), (1,)), ((0,), (0,)))
    np.testing.assert_allclose(dot_general_elementwise(x, y, dn), lax.dot_general(x, y, dn), rtol=1e-5, atol=1e-6)


def test_rewritten_function_equals_original_under_vmap_and_keeps_large_matmuls():
    """A solve, a Joseph-form product and a 42 x 200 layer: same values; the layer stays a dot."""
    w = jax.random.normal(jax.random.key(2), (42, 200))

    def f(A, b, z):
        K = jnp.linalg.solve(A, b)
        return K.T @ A @ K, jnp.tanh(z @ w)

    A = jnp.eye(4) + 0.2 * jax.random.normal(jax.random.key(3), (8, 4, 4))
    b = jax.random.normal(jax.random.key(4), (8, 4, 2))
    z = jax.random.normal(jax.random.key(5), (8, 42))
    ref = jax.vmap(f)(A, b, z)
    got = jax.jit(jax.vmap(small_ops_elementwise(f)))(A, b, z)
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)
    hlo = jax.jit(jax.vmap(small_ops_elementwise(f))).lower(A, b, z).as_text()
    assert "lapack" not in hlo and "triangular_solve" not in hlo
    assert hlo.count("dot_general") == 1   # only the 42 x 200 layer


def _primitives(jaxpr) -> set:
    """Every primitive name of a jaxpr, nested jaxprs (pjit, custom_linear_solve, scan, cond) included."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else [p]):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    names |= _primitives(inner)
    return names


def test_the_rewrite_holds_for_runs_sharded_over_a_mesh():
    """`magic_jax.sweep` traces its chunks on inputs sharded over a mesh; their avals then name the mesh. The rewrite
    once compared avals whole, found them changed, and kept every solve as written (a LAPACK call per run)."""
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("runs",))   # as `magic_jax.sweep` makes it
    runs = NamedSharding(mesh, PartitionSpec("runs"))
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 4, 4)).astype(np.float32) + 4 * np.eye(4, dtype=np.float32)
    b = rng.normal(size=(8, 4)).astype(np.float32)
    idx = jax.device_put(np.arange(8), runs)       # as a sweep chunk: run indices sharded, the points gathered
    solve = small_ops_elementwise(lambda m, v: jnp.linalg.solve(m, v) + m @ v)
    f = jax.jit(lambda a, b, i: jax.vmap(lambda i: solve(a[i], b[i]))(i), out_shardings=runs)
    prims = _primitives(f.trace(a, b, idx).jaxpr.jaxpr)
    assert not prims & {"lu", "triangular_solve", "dot_general"}, prims
    np.testing.assert_allclose(f(a, b, idx), np.linalg.solve(a, b[..., None])[..., 0] + np.einsum("bij,bj->bi", a, b),
                               rtol=1e-5, atol=1e-5)
