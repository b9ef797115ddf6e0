"""magic_jax.small_ops: tiny products, LU and triangular solves rewritten elementwise give lax's results."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from magic_jax import small_ops
from magic_jax.small_ops import (dot_general_elementwise, first_argmax, lu_unrolled, small_ops_elementwise,
                                 triangular_solve_unrolled, unrolled_sum)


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


@pytest.fixture
def gpu_rewrite(monkeypatch):
    """The rewrite as a GPU runs it (``small_ops.straight_line``), on this CPU."""
    from magic_jax import small_ops

    monkeypatch.setattr(small_ops, "STRAIGHT_LINE", True)


def test_the_straight_line_form_is_the_gpus():
    from magic_jax import small_ops

    assert small_ops.STRAIGHT_LINE is None and small_ops.straight_line() == (jax.default_backend() != "cpu")


def test_straight_line_rewrite_equals_the_original(gpu_rewrite):
    """The Joseph-form update and solves of `test_rewritten_function_equals_original...` with sums as adds, the LU's
    pivots by compares: same values, and no reduce left but the MLP-sized layer's."""
    def f(A, b):
        K = jnp.linalg.solve(A, b)
        return K.T @ A @ K

    A = jnp.eye(4) + 0.2 * jax.random.normal(jax.random.key(3), (8, 4, 4))
    b = jax.random.normal(jax.random.key(4), (8, 4, 2))
    np.testing.assert_allclose(jax.jit(jax.vmap(small_ops_elementwise(f)))(A, b), jax.vmap(f)(A, b), rtol=1e-4,
                               atol=1e-5)
    hlo = jax.jit(jax.vmap(small_ops_elementwise(f))).lower(A, b).as_text()
    assert "reduce" not in hlo and "dot_general" not in hlo and "lapack" not in hlo


def test_first_argmax_is_argmax_with_ties_and_nans():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 3, size=(200, 4)).astype(np.float32)    # many ties
    x[rng.random(x.shape) < 0.15] = np.nan                      # NaNs anywhere, some rows with several
    x[0] = np.nan
    x[1] = -np.inf
    for n in (1, 2, 3, 4):
        np.testing.assert_array_equal(jax.jit(first_argmax)(x[:, :n]), np.argmax(x[:, :n], axis=-1))


def test_unrolled_sum_adds_first_term_first_and_has_no_reduce():
    x = jax.random.normal(jax.random.key(0), (64, 3))
    np.testing.assert_array_equal(jax.jit(unrolled_sum)(x), (x[:, 0] + x[:, 1]) + x[:, 2])
    np.testing.assert_allclose(unrolled_sum(x), x.sum(-1), rtol=1e-6, atol=1e-6)
    assert "reduce" not in jax.jit(unrolled_sum).lower(x).as_text()


def test_short_scans_are_unrolled_in_full_with_the_same_values(gpu_rewrite):
    """The world's RK4 substeps (a scan of 2) become straight-line code; longer scans stay loops."""
    def f(z, xs):
        c, ys = lax.scan(lambda c, x: (c * 2.0 + x, (c + x, c.sum())), z, xs)             # length 4: unrolled
        c, _ = lax.scan(lambda c, _: (0.5 * c + 1.0, None), c, None, length=3, reverse=True)  # unrolled
        c, _ = lax.scan(lambda c, _: (jnp.sin(c), None), c, None, length=8)                # a loop still
        return c, ys

    z, xs = jnp.arange(3.0), jnp.arange(12.0).reshape(4, 3)
    ref = jax.jit(f)(z, xs)
    got = jax.jit(small_ops_elementwise(f))(z, xs)
    jax.tree.map(np.testing.assert_array_equal, got, ref)
    assert jax.jit(f).lower(z, xs).as_text().count("stablehlo.while") == 3
    assert jax.jit(small_ops_elementwise(f)).lower(z, xs).as_text().count("stablehlo.while") == 1
    small_ops.STRAIGHT_LINE = False   # the CPU's form keeps its loops (the fixture restores the setting)
    assert jax.jit(small_ops_elementwise(f)).lower(z, xs).as_text().count("stablehlo.while") == 3


def test_an_analytic_world_steps_elementwise_and_an_mjx_world_as_written(monkeypatch):
    """`rollout.step_world`: MAGIC_JAX_SMALL_OPS=1 rewrites a world's step on a GPU, and only where the world allows
    it."""
    from envs.tracked_analytic import TrackedAnalyticWorld
    from magic_jax import rollout, small_ops

    world = TrackedAnalyticWorld(dt=0.05)
    wp = world.default_params()
    ws = world.reset(wp, jax.random.key(0))
    u = jnp.array([0.4, -0.2])
    assert rollout.step_world(world) == world.step            # MAGIC_JAX_SMALL_OPS=0, the default here
    monkeypatch.setattr(rollout, "SMALL_OPS", "1")
    monkeypatch.setattr(small_ops, "STRAIGHT_LINE", False)
    assert rollout.step_world(world) == world.step            # the CPU's form: the world as written
    monkeypatch.setattr(small_ops, "STRAIGHT_LINE", True)
    fast = rollout.step_world(world)
    assert fast != world.step
    hlo, as_written = (jax.jit(f).lower(wp, ws, u).as_text() for f in (fast, world.step))
    assert "dot_general" in as_written and "dot_general" not in hlo           # 2 x 2 products elementwise
    # the RK4 substeps unrolled (the loop left is the noise draw's, inside its cond)
    assert hlo.count("stablehlo.while") == as_written.count("stablehlo.while") - 1
    got, ref = fast(wp, ws, u), world.step(wp, ws, u)
    np.testing.assert_array_equal(jax.random.key_data(got.key), jax.random.key_data(ref.key))
    for a, b in ((got.q, ref.q), (got.v, ref.v), (got.noise, ref.noise)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

    class AsWritten:   # a world without ``elementwise_step`` (the MJX worlds)
        step = world.step

    assert rollout.step_world(AsWritten()) is AsWritten.step


def test_a_nested_rewrite_that_would_change_types_runs_as_written_and_says_so(monkeypatch):
    """The fallback of ``_rewrite_closed`` (never expected) keeps the original jaxpr and warns, not silently."""
    cj = jax.make_jaxpr(lambda a, b: a @ b)(jnp.ones((2, 2)), jnp.ones((2,)))
    real_eval = small_ops._eval
    monkeypatch.setattr(small_ops, "_eval", lambda *a: [x.astype(jnp.float16) for x in real_eval(*a)])
    with pytest.warns(RuntimeWarning, match="runs as written"):
        kept = small_ops._rewrite_closed(cj)
    assert kept is cj
