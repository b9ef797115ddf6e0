"""Tiny matrix products as elementwise multiply-and-sum, for vmapped closed loops on the CPU and the GPU.

The controller and the adaptation law are written per seed with 2 x 2, 2 x 4 and 4 x 4 products (``@``,
``einsum``, and the ones inside ``jnp.linalg.solve``). Under ``vmap`` each becomes a batched ``dot_general``, which
XLA's CPU backend runs as one small matrix multiply per seed, at about 1-2 microseconds each: with some twenty of
them per step the adaptation law cost about 20x the world and the MLP together (``experiments.profile_rollout``).
Written as a broadcast multiply and a sum over the contracted axis the same product is an elementwise loop that
XLA fuses with its neighbours.

``small_ops_elementwise(f)`` traces ``f`` to a jaxpr and evaluates it with every tiny ``dot_general`` (contraction
of at most ``MAX_CONTRACTION`` and at most ``MAX_OUTPUT`` outputs per call, before any ``vmap``) replaced that way,
inside nested jaxprs (scan, cond, while, pjit, custom_jvp/custom_linear_solve) too. Larger products (the MLP's
layers) stay matrix multiplies. The equations do not change; the sum over the 2-4 contracted terms may round
differently from the matrix-multiply kernel's (float32 tolerance, not bit for bit).

On a GPU (``straight_line``) the sums are chains of adds, the LU's pivot search a chain of compares, and scans of at
most ``MAX_UNROLL`` iterations are unrolled, so that XLA fuses them: the DNN-Phi closed loop went from 2.3e8 to
2.8e8 steps/s at 262 144 seeds on an H200, and the analytic worlds' steps (`magic_jax.rollout.step_world`) are
rewritten there too. On the CPU the rewrite is as it was.
"""
from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.lax import linalg
from jax.extend import core as jcore

MAX_CONTRACTION = 16
MAX_OUTPUT = 64
# Whether the rewrite also writes its sums over the contracted axis, the LU's pivot search and scans of at most
# MAX_UNROLL iterations as straight-line code (``straight_line``). None: on a GPU, not on the CPU. Tests set it.
STRAIGHT_LINE = None


def straight_line() -> bool:
    """On a GPU every ``reduce`` and every loop ends an XLA fusion, so each 2-4-term sum of the adaptation law and each
    RK4 substep was a kernel of its own (about 130 per closed-loop step); as chains of adds, selects and unrolled
    iterations they fuse (90). On the CPU XLA runs the reductions inside its loop fusions, and the straight-line form
    ran the closed loop up to 2x slower at 1 024 seeds (BENCHMARKS.md, thirteenth session), so there it stays off."""
    return jax.default_backend() != "cpu" if STRAIGHT_LINE is None else bool(STRAIGHT_LINE)


def is_tiny(lhs_shape, rhs_shape, dimension_numbers) -> bool:
    """Whether a dot_general of these (unbatched) shapes is rewritten."""
    (lc, rc), (lb, rb) = dimension_numbers
    contraction = int(np.prod([lhs_shape[i] for i in lc], dtype=np.int64))
    batch = int(np.prod([lhs_shape[i] for i in lb], dtype=np.int64))
    free_l = int(np.prod([d for i, d in enumerate(lhs_shape) if i not in lc and i not in lb], dtype=np.int64))
    free_r = int(np.prod([d for i, d in enumerate(rhs_shape) if i not in rc and i not in rb], dtype=np.int64))
    return contraction <= MAX_CONTRACTION and batch * free_l * free_r <= MAX_OUTPUT


def dot_general_elementwise(lhs, rhs, dimension_numbers, preferred_element_type=None):
    """``lax.dot_general`` as broadcast multiply + sum over the contracted axes (same output layout)."""
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [i for i in range(lhs.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(rhs.ndim) if i not in rc and i not in rb]
    lt = jnp.transpose(lhs, (*lb, *lf, *lc))
    rt = jnp.transpose(rhs, (*rb, *rf, *rc))
    nb, nlf, nrf, nc = len(lb), len(lf), len(rf), len(lc)
    c_shape = lt.shape[nb + nlf:]
    lt = lt.reshape(lt.shape[:nb + nlf] + (1,) * nrf + (int(np.prod(c_shape, dtype=np.int64)),))
    rt = rt.reshape(rt.shape[:nb] + (1,) * nlf + rt.shape[nb:nb + nrf] + (int(np.prod(c_shape, dtype=np.int64)),))
    dtype = preferred_element_type or jnp.result_type(lhs, rhs)
    prod = lt.astype(dtype) * rt.astype(dtype)
    return unrolled_sum(prod) if straight_line() else jnp.sum(prod, axis=-1)


def unrolled_sum(x):
    """Sum over the last (small) axis as a chain of adds, first term first: elementwise code that XLA fuses with its
    neighbours, where a ``reduce`` ends a GPU fusion (one kernel per reduction)."""
    out = x[..., 0]
    for c in range(1, x.shape[-1]):
        out = out + x[..., c]
    return out


def first_argmax(x):
    """``jnp.argmax(x, axis=-1)`` for a small last axis by a chain of compares and selects (no ``reduce``): the first
    largest entry, or the first NaN, as argmax."""
    best, index = x[..., 0], jnp.zeros(x.shape[:-1], jnp.int32)
    for i in range(1, x.shape[-1]):
        take = (x[..., i] > best) | (jnp.isnan(x[..., i]) & ~jnp.isnan(best))
        best, index = jnp.where(take, x[..., i], best), jnp.where(take, i, index)
    return index


MAX_SOLVE = 4   # largest matrix whose LU and triangular solves are unrolled
MAX_UNROLL = 4  # longest scan unrolled in full where ``straight_line`` (the world's RK4 substeps)


def _select_row(a, p, n):
    """Row p (a traced index) of a (..., n, k) by a chain of selects: exact, no gather."""
    row = a[..., 0, :]
    for i in range(1, n):
        row = jnp.where((p == i)[..., None], a[..., i, :], row)
    return row


def lu_unrolled(a, pivot_dtype, perm_dtype):
    """``lax.linalg.lu`` of a small (..., n, n) matrix by Gaussian elimination with partial pivoting (the first
    largest |entry| of the column, as LAPACK's getrf), unrolled: returns (lu, pivots, permutation)."""
    n = a.shape[-1]
    rows = jnp.arange(n)
    perm = jnp.broadcast_to(rows, a.shape[:-2] + (n,)).astype(perm_dtype)
    pivots = []
    for j in range(n):
        col = jnp.abs(a[..., j:, j])
        p = j + (first_argmax(col) if straight_line() else jnp.argmax(col, axis=-1))
        pivots.append(p)
        row_j, row_p = a[..., j, :], _select_row(a, p, n)
        at_j, at_p = (rows == j)[..., :, None], (rows[:, None] == p[..., None, None])
        a = jnp.where(at_j, row_p[..., None, :], jnp.where(at_p, row_j[..., None, :], a))
        perm_p = _select_row(perm[..., :, None], p, n)[..., 0]
        perm = jnp.where(rows == j, perm_p[..., None], jnp.where(rows == p[..., None], perm[..., j:j + 1], perm))
        if j + 1 < n:
            lower = a[..., j + 1:, j] / a[..., j, j][..., None]
            a = a.at[..., j + 1:, j].set(lower)
            a = a.at[..., j + 1:, j + 1:].add(-lower[..., :, None] * a[..., j, j + 1:][..., None, :])
    return a, jnp.stack(pivots, axis=-1).astype(pivot_dtype), perm


def triangular_solve_unrolled(a, b, *, left_side, lower, transpose_a, conjugate_a, unit_diagonal):
    """``lax.linalg.triangular_solve`` for a small (..., n, n) a by unrolled substitution."""
    if conjugate_a and jnp.iscomplexobj(a):
        a = jnp.conj(a)
    if transpose_a:
        a, lower = jnp.swapaxes(a, -1, -2), not lower
    if not left_side:   # x a = b  <=>  a^T x^T = b^T
        a, lower, b = jnp.swapaxes(a, -1, -2), not lower, jnp.swapaxes(b, -1, -2)
    n = a.shape[-1]
    order = range(n) if lower else range(n - 1, -1, -1)
    x = [None] * n
    for i in order:
        acc = b[..., i, :]
        for j in (range(i) if lower else range(i + 1, n)):
            acc = acc - a[..., i, j][..., None] * x[j]
        x[i] = acc if unit_diagonal else acc / a[..., i, i][..., None]
    x = jnp.stack(x, axis=-2)
    return x if left_side else jnp.swapaxes(x, -1, -2)


def _type(aval):
    """What a rewritten jaxpr must keep of an input or output: shape, dtype and weak type. Not the sharding: traced
    under a mesh (`magic_jax.sweep`'s chunks), the original's avals name that abstract mesh and the re-traced ones
    do not, and comparing them whole had every nested jaxpr fall back to the original."""
    return aval.shape, aval.dtype, aval.weak_type


def _rewrite_closed(cj: jcore.ClosedJaxpr) -> jcore.ClosedJaxpr:
    avals = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype, weak_type=v.aval.weak_type) for v in cj.jaxpr.invars]
    new = jax.make_jaxpr(lambda *args: _eval(cj.jaxpr, cj.consts, *args))(*avals)
    got, want = [_type(v.aval) for v in new.jaxpr.outvars], [_type(v.aval) for v in cj.jaxpr.outvars]
    if got != want:
        # never expected: keep the original (correct, but its tiny products and solves stay library calls), and
        # say so, since the loop then runs slower without any other sign
        warnings.warn(f"magic_jax.small_ops: rewriting a nested jaxpr would change its output types ({got} instead "
                      f"of {want}); it runs as written", RuntimeWarning, stacklevel=2)
        return cj
    return new


def _rewrite_param(value):
    if isinstance(value, jcore.ClosedJaxpr):
        return _rewrite_closed(value)
    if isinstance(value, tuple) and any(isinstance(v, jcore.ClosedJaxpr) for v in value):
        out = tuple(_rewrite_param(v) for v in value)
        return type(value)(*out) if hasattr(value, "_fields") else out
    return value


def _eval(jaxpr: jcore.Jaxpr, consts, *args):
    env = {}

    def read(v):
        return v.val if isinstance(v, jcore.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        prim = eqn.primitive
        if prim is lax.dot_general_p and is_tiny(invals[0].shape, invals[1].shape, eqn.params["dimension_numbers"]):
            outvals = [dot_general_elementwise(*invals, eqn.params["dimension_numbers"],
                                               eqn.params.get("preferred_element_type"))]
        elif prim is linalg.lu_p and invals[0].shape[-1] == invals[0].shape[-2] <= MAX_SOLVE:
            outvals = list(lu_unrolled(invals[0], eqn.outvars[1].aval.dtype, eqn.outvars[2].aval.dtype))
        elif prim is linalg.triangular_solve_p and invals[0].shape[-1] <= MAX_SOLVE:
            outvals = [triangular_solve_unrolled(*invals, **eqn.params)]
        else:
            params = {k: _rewrite_param(p) for k, p in eqn.params.items()}
            if prim is lax.scan_p and 1 < params["length"] <= MAX_UNROLL and straight_line():
                # unrolled in full: straight-line code that XLA fuses across iterations (a loop ends every fusion
                # at its boundary), the same operations in the same order
                params["unroll"] = params["length"]
            with eqn.ctx.manager:
                outvals = prim.bind(*invals, **prim.get_bind_params(params))
            if not eqn.primitive.multiple_results:
                outvals = [outvals]
        for v, x in zip(eqn.outvars, outvals):
            if not isinstance(v, jcore.DropVar):
                env[v] = x
    return [read(v) for v in jaxpr.outvars]


def small_ops_elementwise(f):
    """``f`` with its tiny matrix products, LU factorisations and triangular solves evaluated elementwise (module docstring); same signature and outputs."""

    @functools.wraps(f)
    def wrapped(*args):
        flat, tree = jax.tree.flatten(args)
        # Leaves that are not arrays or numbers (an object a caller passes whole) are closed over, not traced.
        traced = [isinstance(x, (jax.Array, np.ndarray, np.generic, bool, int, float, complex)) for x in flat]
        dynamic = [x for x, t in zip(flat, traced) if t]

        def call(*dynamic):
            it = iter(dynamic)
            return f(*jax.tree.unflatten(tree, [next(it) if t else x for x, t in zip(flat, traced)]))

        closed, out_shape = jax.make_jaxpr(call, return_shape=True)(*dynamic)
        out = _eval(closed.jaxpr, closed.consts, *dynamic)
        return jax.tree.unflatten(jax.tree.structure(out_shape), out)

    return wrapped
