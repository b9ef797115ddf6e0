"""The tracked analytic world's closed loop with an MLP basis, fused into one GPU kernel (Pallas, Triton backend).

`magic_jax.rollout.monte_carlo` runs the closed loop as XLA compiles it: a ``lax.scan`` over time whose body, on a
GPU, is about 90 kernels per step, each reading and writing the seeds' state in HBM, and Phi's hidden layers go
through HBM as well (BENCHMARKS.md, issue 14's profile: 3.2 ns per seed-step, 8-9 % of the roofline). Here one
kernel runs a block of seeds through every step: the state (pose, velocity, theta_hat, Gamma, the last interval's
u and H) stays on chip for the whole run, Phi's layers in registers and shared memory, and each step reads only
the reference sample, the feature rows under the tracks, eta under the centre and the weights (from L2).

Measured on an H100 (BENCHMARKS.md, eighteenth session), with the default setting (128 seeds x 4 warps, the
resident order in tiles of 64, the products' operands given half a TF32 ulp in the kernel, the first layer padded
to 208 units): 7.5e8 closed-loop steps/s at 65 536 seeds, 8.1e8 at 262 144 and 8.3e8 at 1 048 576, 25.6 % and
26.4 % of the roofline (3.0x the XLA loop at 262 144 seeds in the seventeenth session). Its HBM traffic is a few
floats per seed-step; it is bound by latency: the first layer's chunks fill 104 KB of shared memory (147 KB in
all), so one block of 4 warps runs per SM, and each step's warpgroup products are waited on one by one. It is
opt-in (``bench_rollout --phi dnn_fused``; by default on a GPU) and no experiment uses it;
``python -m experiments.fused_sass SETTING`` reports registers, spills and SASS per step without a GPU.

It computes what ``monte_carlo`` computes for this one configuration, in other words:
* the world: `envs.tracked_analytic.TrackedAnalyticWorld` with RK4, no sensor noise, any terrain map (clipped at
  the border or wrapped), eta read at the centre, the features the mean of the cells under the two tracks;
* the basis: `magic_jax.networks.MLPBasis` (any depth, widths and activation);
* the controller: `magic_jax.control.make_controller` (the tracked law `eq:main_controller` with its regularised
  2 x 2 solve, input limits), the full law `eq:adapt_law_new` in the exact discretisation with the Kalman sign,
  no Gamma bound, no projection, no low-pass filter.
Anything else raises ``ValueError`` (`check_fusable` names the field; the classes must be these exactly, not
subclasses, whose methods the kernel would not see), as do the inputs `magic_jax.rollout.validate_run` refuses
(e.g. a controller dt other than the world's); use ``monte_carlo`` for them. The kernel computes in float32, also
under ``jax_enable_x64`` (where the library's loop runs in float64).

The arithmetic is the same up to float32 rounding, with two forms that differ from the library's code but not in
exact arithmetic: the 2 x 2 solve of B_hat is the library's closed-form SVD (`magic_jax.laws`) written on scalars,
and the exact measurement update is written with the Kalman gain K = Gamma H^T (H Gamma H^T + R / dt)^-1 where
`magic_jax.adaptation.exact_step` solves (I + Gamma M_d) x = Gamma h (the two are equal; the NumPy loop of
`experiments.bench_rollout` uses the same gain form). Phi's matrix products take the GPU's default float32
precision, as XLA's do (TF32 on an H100). ``tests/test_tracked_fused.py`` checks the kernel, run by Pallas's
interpreter on the CPU, against ``monte_carlo``.

Layout: each per-seed scalar is a vector over the block's seeds (``block``, a power of 2 >= 16); the network's
widths are padded with zeros (the padding adds exact zeros): the input and output to powers of 2 (>= 16), the hidden
widths to a power of 2 up to ``chunk`` and to a multiple of ``chunk`` above it (200 -> 224 for 32; the second to a
multiple of ``tile`` in the tiled and transposed orders); the features are gathered as rows of a (cells, width)
table whose first ``x_dim`` columns are zero, so the input z = [x, E] is one row per seed. In the transposed order
the input has two more columns, of ones (the table's), against which W0^T holds the first layer's bias
(`_bias_columns`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax.experimental import pallas as pl
from jax.extend.core import Primitive
from jax.interpreters import mlir

from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax.adaptation import _forgetting_integral
from magic_jax.laws import TrackedVelocityLaw, floored_svd_2x2
from magic_jax.networks import ACTIVATIONS, MLPBasis
from magic_jax.reference import VelocityReference
from magic_jax.rollout import check_keys, draw_references, validate_run
from magic_jax.vehicle import nominal_matrices


def _pow2(n: int, lo: int = 16) -> int:
    return max(lo, 1 << max(int(n) - 1, 0).bit_length())


def check_fusable(world, wp, cp) -> None:
    """Raise ``ValueError`` naming what the fused kernel does not compute (see the module docstring)."""
    def no(what):
        raise ValueError(f"the fused closed loop (envs.tracked_fused) does not run {what}; use "
                         f"magic_jax.rollout.monte_carlo")

    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((wp, cp))):
        raise ValueError("check_fusable (and fused_monte_carlo, fused_program) read the params' values: call them "
                         "outside jit, with concrete params (the program they return is jitted)")

    if type(world) is not TrackedAnalyticWorld:
        no(f"the world {type(world).__name__} (only TrackedAnalyticWorld itself)")
    if world.integrator != "rk4":
        no(f"integrator={world.integrator!r} (only rk4)")
    if np.any(np.asarray(wp.obs_noise_std) != 0):
        no("sensor noise (obs_noise_std must be 0)")
    if type(cp.basis) is not MLPBasis:
        no(f"the basis {type(cp.basis).__name__} (only MLPBasis itself)")
    if cp.basis.n != 2 or cp.basis.m != 2 or cp.basis.x_dim != 2:
        no(f"a basis of shape {cp.basis.shape} with x_dim {cp.basis.x_dim} (the tracked vehicle's is (2, 2, k), "
           f"x_dim 2)")
    if cp.basis.feature_dim != wp.terrain.features.shape[-1]:
        raise ValueError(f"basis.feature_dim {cp.basis.feature_dim} != the map's {wp.terrain.features.shape[-1]}")
    c = cp.config
    if (c.law, c.discretisation, c.gamma_sign) != ("full", "exact", -1):
        no(f"law={c.law!r}, discretisation={c.discretisation!r}, gamma_sign={c.gamma_sign} (only the full law, "
           f"exact, Kalman sign -1)")
    if not bool(np.asarray(c.enabled)):
        no("a controller without adaptation")
    a = cp.adaptation
    if np.isfinite(np.asarray(a.gamma_max)) or np.isfinite(np.asarray(a.projection_rho)):
        no("a Gamma bound or the control-matrix projection (gamma_max and projection_rho must be inf)")
    if np.any(np.asarray(cp.lpf_alpha) != 1):
        no("the residual low-pass filter (lpf_alpha must be 1)")
    if type(cp.law) is not TrackedVelocityLaw:
        no(f"the law {type(cp.law).__name__} (only TrackedVelocityLaw itself)")
    validate_run(world, wp, cp)   # the library's own checks: gains, shapes, dt equal to the world's
    k = cp.theta0.shape[0]
    if cp.basis.n_theta != k:
        raise ValueError(f"basis.n_theta {cp.basis.n_theta} != len(theta0) {k}")
    shapes = {"law.A": (cp.law.A, (2, 2)), "law.B": (cp.law.B, (2, 2)), "law.k_d": (cp.law.k_d, (2,)),
              "law.sigma_floor": (cp.law.sigma_floor, ()), "adaptation.Q": (cp.adaptation.Q, (k, k)),
              "adaptation.R": (cp.adaptation.R, (2, 2)), "adaptation.gamma0": (cp.adaptation.gamma0, (k, k)),
              "theta_prior": (cp.theta_prior, (k,)), "basis.x_mean": (cp.basis.x_mean, (2,)),
              "basis.x_std": (cp.basis.x_std, (2,)), "terrain.origin": (wp.terrain.origin, (2,))}
    for name, (value, shape) in shapes.items():
        if np.shape(value) != shape:
            raise ValueError(f"{name} must have shape {shape} for the fused closed loop, got {np.shape(value)}")
    for name, value in (("u_min", cp.u_min), ("u_max", cp.u_max)):
        if np.shape(value) not in ((), (2,)):
            raise ValueError(f"{name} must be a scalar or have shape (2,), got {np.shape(value)}")


# --------------------------------------------------------------------------------------------- constants

def _constants(world, wp, cp):
    """Every scalar of the loop in one flat float32 vector (read in the kernel as scalars): (offset of each named
    constant, the vector, padded to a power of 2 >= 128)."""
    A_w, B_w = nominal_matrices(wp.vehicle)
    t = wp.terrain
    names = [("A", cp.law.A), ("B", cp.law.B), ("k_d", cp.law.k_d), ("sigma_floor", cp.law.sigma_floor),
             ("A_w", A_w), ("B_w", B_w), ("x_icr", wp.vehicle.x_icr), ("half_track", wp.half_track_width),
             ("cell", t.cell_size), ("origin", t.origin),
             ("decay", jnp.exp(-cp.adaptation.lam * cp.dt)),
             ("q_int", _forgetting_integral(cp.adaptation.lam, cp.dt) * cp.adaptation.Q),
             ("R_d", cp.adaptation.R / cp.dt), ("dt", cp.dt), ("gamma0", cp.adaptation.gamma0),
             ("theta0", cp.theta0), ("theta_prior", cp.theta_prior),
             ("u_min", jnp.broadcast_to(cp.u_min, (2,))), ("u_max", jnp.broadcast_to(cp.u_max, (2,))),
             ("x_mean", cp.basis.x_mean), ("x_std", cp.basis.x_std)]
    flats = [jnp.asarray(value, jnp.float32).reshape(-1) for _, value in names]
    offsets = dict(zip([name for name, _ in names], np.cumsum([0] + [f.shape[0] for f in flats[:-1]]).tolist()))
    values = jnp.concatenate(flats)
    return offsets, jnp.pad(values, (0, _pow2(values.shape[0], 128) - values.shape[0]))


def _padded_width(d: int, chunk: int, tail: bool = False) -> int:
    """A width padded for the kernel: a power of 2 (>= 16) up to ``chunk``, else a multiple of ``chunk`` or
    (``tail``) whole chunks and a power of 2 (>= 16) for the rest (200 with chunks of 64: 208, not 256)."""
    if d <= chunk:
        return _pow2(d)
    rest = d % chunk
    return -(-d // chunk) * chunk if not tail or rest == 0 else d - rest + min(chunk, _pow2(rest))


def _padded_network(basis: MLPBasis, chunk: int, tile: int | None = None, transposed: bool = False,
                    tf32: bool = False, tail: bool = False):
    """Weights and biases padded with zeros (`_padded_width`; the second hidden layer's width to a multiple of
    ``tile`` if given; ``transposed``: each layer's W^T and b as a column, for the transposed order, and the first
    layer's bias folded into W0^T as two more input columns, `_bias_columns`), the feature normalisation as (1,
    width) rows laid out as the input z = [x, E] (x's columns: mean 0, std 1; padding: mean 0, std 1); ``tf32``: the
    weights rounded to TF32 (`_round_tf32`), for ``rounding="kernel"``; ``tail``: the first hidden layer's width as
    whole chunks and a power of 2 for the rest (`_padded_width`), for ``padding="tail"``."""
    p = basis.params
    depth = len(basis.hidden) + 1
    dims = [basis.x_dim + basis.feature_dim, *basis.hidden, basis.n * basis.m * basis.n_theta]
    pads = [_pow2(dims[0] + 2 * transposed), *[_padded_width(d, chunk, tail and i == 1) for i, d in
                                                enumerate(dims[1:-1], 1)], _pow2(dims[-1])]
    if tile is not None:
        pads[2] = _padded_width(dims[2], tile)
    layers = []
    for i in range(depth):
        W = jnp.asarray(p[f"dense_{i}"]["kernel"], jnp.float32)
        b = jnp.asarray(p[f"dense_{i}"]["bias"], jnp.float32)
        Wp = jnp.zeros((pads[i], pads[i + 1]), jnp.float32).at[:dims[i], :dims[i + 1]].set(W)
        bp = jnp.zeros((1, pads[i + 1]), jnp.float32).at[0, :dims[i + 1]].set(b)
        if transposed and i == 0:   # z's columns dims[0] and dims[0] + 1 are 1 (`_feature_table`)
            hi, lo = _bias_columns(b)
            Wp = Wp.at[dims[0], :dims[1]].set(hi).at[dims[0] + 1, :dims[1]].set(lo)
            bp = jnp.zeros_like(bp)
        if tf32:   # rounded once here, as XLA's pipeline would round them in every product (`_mlp_chunks`)
            Wp = _round_tf32(Wp)
        layers += [Wp.T, bp.T] if transposed else [Wp, bp]
    x_dim = basis.x_dim
    e_mean = jnp.zeros((1, pads[0]), jnp.float32).at[0, x_dim:dims[0]].set(basis.e_mean)
    e_std = jnp.ones((1, pads[0]), jnp.float32).at[0, x_dim:dims[0]].set(basis.e_std)
    return layers, e_mean, e_std, pads


def _bias_columns(b):
    """b as hi + lo (exactly, in float32) with hi a TF32 number (its low 13 mantissa bits zero), so that a TF32
    product with two inputs of 1 adds b to about 2^-21 of it, not TF32's 2^-11: the transposed order's first layer
    adds its bias so, inside the product (`_padded_network`)."""
    hi = jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(b, jnp.uint32) & jnp.uint32(0xFFFFE000),
                                      jnp.float32)
    return hi, b - hi


def _feature_table(terrain, width: int, x_dim: int, ones: int | None = None):
    """(cells, width) rows of the feature map (row-major cells) with the features in columns x_dim: x_dim + p (and
    ones in columns ``ones`` and ``ones + 1``, the transposed order's bias inputs)."""
    h, w, p = terrain.features.shape
    f = jnp.asarray(terrain.features, jnp.float32).reshape(h * w, p)
    table = jnp.zeros((h * w, width), jnp.float32).at[:, x_dim:x_dim + p].set(f)
    return table if ones is None else table.at[:, ones:ones + 2].set(1.0)


# --------------------------------------------------------------------------------------------- TF32 operands

ROUNDINGS = ("kernel", "half", "xla")
PADDINGS = ("chunks", "tail")   # the first hidden layer's width: whole chunks, or whole chunks and a narrower tail


def default_padding(order: str) -> str:
    """``padding=None``'s padding for ``order``: "tail" for the transposed orders (the faster on an H200,
    BENCHMARKS.md, eighteenth session), else "chunks" (the only one the other orders take)."""
    return "tail" if order in TRANSPOSED_ORDERS else "chunks"


def _round_tf32(x):
    """x (float32) rounded to TF32 (10 mantissa bits), to nearest with ties away from zero, in two integer
    operations: what ``cvt.rna.tf32.f32`` gives for finite x and infinities (a NaN whose payload is only in the low 13
    bits would become an infinity)."""
    u = jax.lax.bitcast_convert_type(x, jnp.uint32)
    return jax.lax.bitcast_convert_type((u + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000), jnp.float32)


def _add_half_tf32_ulp(x):
    """x (float32) plus half a TF32 ulp, in one integer addition: `_round_tf32` without its mask. A TF32 tensor-core
    product reads only the top 19 bits of each float32 operand (it drops the low 13), so on the GPU it multiplies
    the same TF32 numbers as on `_round_tf32`'s. For product operands only, on the GPU only (``rounding="half"``;
    the interpreter multiplies all 32 bits and takes `_round_tf32`)."""
    u = jax.lax.bitcast_convert_type(x, jnp.uint32)
    return jax.lax.bitcast_convert_type(u + jnp.uint32(0x1000), jnp.float32)


def _tf32_dot_impl(a, b):
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST, preferred_element_type=jnp.float32)


# a @ b of operands already rounded to TF32 (`_round_tf32`): on the GPU a TF32 product that XLA does not round again;
# elsewhere (Pallas's interpreter) the float32 product, which is exact for TF32 operands but for its sums
_tf32_dot_p = Primitive("tracked_fused_tf32_dot")
_tf32_dot_p.def_impl(_tf32_dot_impl)
_tf32_dot_p.def_abstract_eval(lambda a, b: jax.core.ShapedArray((a.shape[0], b.shape[1]), jnp.float32))
mlir.register_lowering(_tf32_dot_p, mlir.lower_fun(_tf32_dot_impl, multiple_results=False))
_TRITON_RULE: list = []


def _register_tf32_dot_for_triton() -> None:
    """The Pallas Triton lowering of `_tf32_dot_p`: a ``tt.dot`` at TF32 marked ``tf32_arguments_rounded``.

    XLA's Triton pipeline rounds both operands of every TF32 ``tt.dot`` to TF32 before anything else, one inline
    ``cvt.rna.tf32.f32`` per element (3 SASS instructions on sm_90), unless the product carries that mark
    (xla/backends/gpu/codegen/triton/transforms/round_f32_to_tf32_for_tf32_dot_pass.cc). In this kernel that is per
    product, so the weights were rounded on every step and the first layer's input once per output tile: about 2 600
    roundings per thread and step, 43 % of the step's instructions (``experiments.fused_sass``). With ``rounding=
    "kernel"`` the weights are rounded once on the host and each activation once where it is made (`_round_tf32`,
    the same numbers), and the products are marked. Pallas has no public hook for this, so the rule is registered in
    its (private) table of Triton lowering rules, once, when a GPU program is first built."""
    if _TRITON_RULE:
        return
    from jax._src.lib.mlir import ir
    from jax._src.lib.mlir.dialects import arith
    from jax._src.lib.triton import dialect as tt_dialect
    from jax._src.pallas.triton import lowering as triton_lowering

    def rule(ctx, a, b):
        (out,) = ctx.avals_out
        f32 = ir.F32Type.get()
        zeros = tt_dialect.splat(ir.RankedTensorType.get(out.shape, f32), arith.constant(f32, 0.0))
        product = tt_dialect.dot(a, b, zeros, input_precision=tt_dialect.InputPrecision.TF32)
        product.owner.attributes["tf32_arguments_rounded"] = ir.UnitAttr.get()
        return product

    triton_lowering.register_lowering(_tf32_dot_p)(rule)
    _TRITON_RULE.append(rule)


# --------------------------------------------------------------------------------------------- the kernel

def _solve_2x2(a, b, c, d, r0, r1, sigma_floor):
    """`magic_jax.laws._regularised_solve_2x2` on per-seed scalars: x with [[a, b], [c, d]] x ~= r through the
    library's closed-form SVD (`magic_jax.laws.floored_svd_2x2`), its two rotations written out."""
    inv1, inv2, phi, theta, _ = floored_svd_2x2(a, b, c, d, sigma_floor)
    cp_, sp_ = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    w0 = inv1 * (cp_ * r0 + sp_ * r1)       # diag(inv) Rot(phi)^T r
    w1 = inv2 * (-sp_ * r0 + cp_ * r1)
    return ct * w0 + st * w1, -st * w0 + ct * w1   # Rot(theta)^T w


MLP_ORDERS = ("stream", "loop", "tiled", "transposed", "resident", "flipped")
TILED_ORDERS = ("tiled", "transposed", "resident", "flipped")   # with an output tile, for two hidden layers only
TRANSPOSED_ORDERS = ("transposed", "resident", "flipped")   # the orders on W^T z^T (`_padded_network(transposed=True)`)


def _mlp_chunks(z, layer_refs, pads, chunk, act, zero, order="stream", tile=None, zero_at=None, rounding="xla"):
    """The MLP on a block of inputs z (block, pads[0]) with every hidden layer in column chunks of at most ``chunk``
    (each product a (block, chunk) x (chunk, chunk) tile, so no operand outgrows shared memory), the first hidden
    layer streamed: each of its chunks goes into the second layer's sums as soon as it is made. Returns the output
    (block, pads[-1]) before any activation. ``zero`` is a 0 that the compiler cannot see (read from memory each
    step): added to the weights' row offsets, it keeps their loads inside the time loop. Hoisted out of it, every
    weight tile would stay in shared memory for the whole run, 352 KB for the bench's 42-200-200-16 network, more
    than an H100/H200 has (227 KB; the first GPU run failed so).

    ``order`` (`MLP_ORDERS`) arranges the products, with the same sums in the same order as "stream" (but for the
    transposed order's first-layer bias, added inside its product):
    * "stream": unrolled, the second layer's sums over all its output chunks live at once (block x 224 floats for
      the bench's network);
    * "loop": the same with the streamed first layer as a ``lax.fori_loop`` over its chunks (a loop whose weight
      loads Triton's software pipeliner can issue ahead of the products, ``num_stages`` > 1);
    * "tiled" (two hidden layers only): a ``lax.fori_loop`` over the second layer's output tiles (``tile`` columns,
      default ``chunk``), each summed over the first layer's chunks, recomputed for each (more products: the first
      layer's once per output tile), and put through the output layer at once, so only one tile of the second
      layer's sums is live. With ``tile`` > ``chunk`` the output layer sums in tiles of ``tile``, not ``chunk``.
      ``zero_at(j)`` is another unseen 0, read in its loop: the offsets of the loads there add it, so that they are
      made in the loop, not hoisted out of it and kept in registers (56 for the bench's W1 row offsets alone);
    * "transposed" (two hidden layers only): the tiled order on the transposed layers, h^T = W^T z^T, the seeds as
      the products' columns, so that the weights are the left operand (read from shared memory) and z^T and each
      chunk of the first layer the right one (also in shared memory), not registers; ``layer_refs`` hold W^T and
      the biases as columns (`_padded_network`);
    * "resident" (two hidden layers only): the transposed order with the first layer made once per step, before the
      tile loop, not once per output tile: Triton keeps its chunks in shared memory for the loop (all of them: 128
      KB for 128 seeds and the bench's 256 padded units, so one instance fits on an SM, not two);
    * "flipped" (two hidden layers only): the resident order with the first layer made as z W0, the seeds the
      product's rows, and transposed after: its outputs' pairs in a thread then run along the units, which are
      contiguous in the second layer's operand, so they are stored to shared memory in pairs, not one by one
      (fewer stores, more uniform-register moves and spills: slower by `experiments.fused_sass`'s count).

    The first hidden layer's chunks may end in a narrower one (``padding="tail"``, `_padded_width`: 64, 64, 64, 16
    for 200 units); its products are then 16 rows, not 64.

    ``rounding`` (`ROUNDINGS`): "xla" leaves the products' TF32 rounding of their operands to XLA (every product
    rounds both, `_register_tf32_dot_for_triton`); "kernel" rounds z and each activation once where it is made
    (`_round_tf32`; the weights come rounded, ``_padded_network(tf32=True)``) and takes the products as `_tf32_dot_p`,
    which XLA does not round again. "half" is "kernel" with half a TF32 ulp added in place of the rounding
    (`_add_half_tf32_ulp`): the tensor cores drop the low bits themselves. The numbers are the same on the GPU
    (bit-identical: "kernel" on an H100, BENCHMARKS.md, seventeenth session; "half" on an H200, eighteenth)."""
    depth = len(pads) - 1
    if rounding in ("kernel", "half"):
        rnd = _round_tf32 if rounding == "kernel" else _add_half_tf32_ulp
        z, act = rnd(z), (lambda x, act=act, rnd=rnd: rnd(act(x)))
        dot = _tf32_dot_p.bind
    else:
        dot = lambda a, w: jnp.dot(a, w, preferred_element_type=jnp.float32)  # noqa: E731

    def spans(width, chunk=chunk):   # whole chunks (or one of ``width``) and a narrower rest (``padding="tail"``)
        size = min(width, chunk)
        return [(i, min(size, width - i)) for i in range(0, width, size)]

    def W(i, rows, cols, zero=zero):
        return layer_refs[2 * i][pl.ds(rows[0] + zero, rows[1]), pl.ds(cols[0], cols[1])]

    def b(i, cols, zero=zero):
        return layer_refs[2 * i + 1][:, pl.ds(cols[0] + zero, cols[1])]

    first = lambda c, bz=zero: dot(z, W(0, (0, pads[0]), c)) + b(0, c, bz)  # noqa: E731
    if depth == 1:
        return first((0, pads[1]))
    # layers 0 and 1: stream layer 0's chunks into layer 1's sums
    outs = spans(pads[2])
    ins = spans(pads[1])
    if order in TRANSPOSED_ORDERS:
        if depth != 3:
            raise ValueError(f"the {order} order needs two hidden layers, got {depth - 1}")
        outs = spans(pads[2], tile or chunk)
        size, finals = outs[0][1], spans(pads[3])
        zT = z.T   # layer_refs hold W^T, so W(i, rows, cols) reads W^T's rows (outputs) and columns (inputs)

        def bt(i, rows, zero=zero):
            return layer_refs[2 * i + 1][pl.ds(rows[0] + zero, rows[1]), :]

        def firstT(c, zj):   # W0^T read in the tile loop too: hoisted, its tiles would hold 64 KB of shared memory
            return dot(W(0, c, (0, pads[0]), zj), zT)   # the bias is in W0^T (`_padded_network`)

        def first_flipped(c):   # (z W0)^T: the seeds the rows of the product, made and then transposed
            return dot(z, W(0, c, (0, pads[0])).T).T

        made = None
        if order == "resident":
            made = [act(firstT(c, zero)) for c in ins]
        elif order == "flipped":
            made = [act(first_flipped(c)) for c in ins]

        def tileT(j, out):
            o, zj = (j * size, size), zero_at(j)
            h1 = (lambda i, c: made[i]) if made else (lambda i, c: act(firstT(c, zj)))   # noqa: E731
            a = dot(W(1, o, ins[0], zj), h1(0, ins[0])) + bt(1, o, zj)
            for i, c in enumerate(ins[1:], 1):
                a = dot(W(1, o, c, zj), h1(i, c)) + a
            h = act(a)
            return tuple(y + dot(W(2, f, o, zj), h) for y, f in zip(out, finals))

        # (the second layer is padded to whole tiles: a narrower last tile, outside the loop, took 256 KB of shared
        # memory with the bench's network, more than an SM has)
        out = jax.lax.fori_loop(0, len(outs), tileT,
                                tuple(jnp.zeros((f[1], z.shape[0]), jnp.float32) for f in finals))
        out = [y + bt(2, f) for y, f in zip(out, finals)]
        return (out[0] if len(out) == 1 else jnp.concatenate(out, axis=0)).T
    if order == "tiled":
        if depth != 3:
            raise ValueError(f"the tiled order needs two hidden layers, got {depth - 1}")
        outs = spans(pads[2], tile or chunk)
        size, finals = outs[0][1], spans(pads[3])

        def tile(j, out):
            o, zj = (j * size, size), zero_at(j)
            a = dot(act(first(ins[0], zj)), W(1, ins[0], o, zj)) + b(1, o, zj)
            for c in ins[1:]:
                a = dot(act(first(c, zj)), W(1, c, o, zj)) + a
            h = act(a)
            return tuple(y + dot(h, W(2, o, f, zj)) for y, f in zip(out, finals))

        out = jax.lax.fori_loop(0, len(outs), tile, tuple(jnp.zeros((z.shape[0], f[1]), jnp.float32) for f in finals))
        out = [y + b(2, f) for y, f in zip(out, finals)]
        return out[0] if len(out) == 1 else jnp.concatenate(out, axis=1)
    h = act(first(ins[0]))
    acc = [dot(h, W(1, ins[0], o)) + b(1, o) for o in outs]
    if order == "loop" and len(ins) > 1:
        size = ins[0][1]

        def stream(j, acc):
            c = (j * size, size)
            h = act(first(c))
            return tuple(dot(h, W(1, c, o)) + a for a, o in zip(acc, outs))

        acc = list(jax.lax.fori_loop(1, len(ins), stream, tuple(acc)))
    else:
        for c in ins[1:]:
            h = act(first(c))
            acc = [dot(h, W(1, c, o)) + a for a, o in zip(acc, outs)]
    for i in range(2, depth):
        ins, outs = outs, spans(pads[i + 1])
        hs = [act(a) for a in acc]
        acc = [sum(dot(h, W(i, c, o)) for h, c in zip(hs, ins)) + b(i, o) for o in outs]
    return acc[0] if len(acc) == 1 else jnp.concatenate(acc, axis=1)


def _make_kernel(*, steps, k, pads, chunk, activation, offsets, map_shape, wrap, substeps, block, order, tile,
                 rounding):
    n, m = 2, 2
    rows, cols = map_shape
    act = ACTIVATIONS[activation]
    out_pad = pads[-1]

    def kernel(c_ref, zero_ref, q0_ref, ref_ref, feat_ref, eta_ref, e_mean_ref, e_std_ref, *rest):
        layer_refs, out_ref = rest[:-1], rest[-1]

        def c0(name, i=0):
            return c_ref[offsets[name] + i]

        zeros = jnp.zeros((block,), jnp.float32)

        def body(t, carry):
            zero = zero_ref[t]

            def c(name, i=0):   # read each step (zero): hoisted out of the loop, the constants pin registers
                return c_ref[offsets[name] + i + zero]

            hw, cell = c("half_track"), c("cell")     # the rest after Phi, so that they are not live across it
            ox, oy = c("origin", 0), c("origin", 1)
            x_mean, x_std = [c("x_mean", 0), c("x_mean", 1)], [c("x_std", 0), c("x_std", 1)]
            size_x = jnp.float32(cols) * cell       # map_position's size, float32 as there
            size_y = jnp.float32(rows) * cell
            z_cols = jax.lax.broadcasted_iota(jnp.int32, (block, e_mean_ref.shape[1]), 1)

            def cell_of(x, y):
                col = jnp.clip(jnp.floor((x - ox) / cell).astype(jnp.int32), 0, cols - 1)
                row = jnp.clip(jnp.floor((y - oy) / cell).astype(jnp.int32), 0, rows - 1)
                return row * cols + col

            def fold(x, y):
                if not wrap:
                    return x, y
                return ox + jnp.mod(x - ox, size_x), oy + jnp.mod(y - oy, size_y)

            def phi_of(v0, v1, fx, fy, psi, zero):
                """Phi(x, E) (`magic_jax.networks.MLPBasis`) as [n][m][k] per-seed vectors; (fx, fy) the position on
                the map (`fold`)."""
                lx, ly = -jnp.sin(psi), jnp.cos(psi)
                left = feat_ref[cell_of(fx + hw * lx, fy + hw * ly), :]
                right = feat_ref[cell_of(fx - hw * lx, fy - hw * ly), :]
                E = 0.5 * (left + right)
                width = e_mean_ref.shape[1]     # the normalisation read each step (zero): hoisted, it pins registers
                z = (E - e_mean_ref[:, pl.ds(zero, width)]) / e_std_ref[:, pl.ds(zero, width)]
                z = jnp.where(z_cols == 0, ((v0 - x_mean[0]) / x_std[0])[:, None], z)
                z = jnp.where(z_cols == 1, ((v1 - x_mean[1]) / x_std[1])[:, None], z)
                z = _mlp_chunks(z, layer_refs, pads, chunk, act, zero, order, tile, lambda j: zero_ref[j], rounding)
                # the output's columns as per-seed vectors: its rows split apart (Triton's split, in halves), not one
                # masked sum per column (which took 1 100 of the step's 8 900 SASS instructions per warp)
                cols_ = [r.reshape(block) for r in jnp.split(z.T, out_pad, axis=0)]
                return [[[cols_[a * m * k + b * k + j] for j in range(k)] for b in range(m)] for a in range(n)]

            def f(px, py, psi, v0, v1, Bu0, Bu1):
                cs, sn = jnp.cos(psi), jnp.sin(psi)
                return (cs * v0 + x_icr * sn * v1, sn * v0 - x_icr * cs * v1, v1,
                        A_w[0][0] * v0 + A_w[0][1] * v1 + Bu0, A_w[1][0] * v0 + A_w[1][1] * v1 + Bu1)

            px, py, psi, v0, v1, vp0, vp1, up0, up1, Hp, theta, G, err, _ = carry
            fx, fy = fold(px, py)    # the map position, for the features now and for eta at the world step
            phi = phi_of(v0, v1, fx, fy, psi, zero)
            A = [[c("A", 0), c("A", 1)], [c("A", 2), c("A", 3)]]
            B = [[c("B", 0), c("B", 1)], [c("B", 2), c("B", 3)]]
            A_w = [[c("A_w", 0), c("A_w", 1)], [c("A_w", 2), c("A_w", 3)]]
            B_w = [[c("B_w", 0), c("B_w", 1)], [c("B_w", 2), c("B_w", 3)]]
            k_d = [c("k_d", 0), c("k_d", 1)]
            R_d = [[c("R_d", 0), c("R_d", 1)], [c("R_d", 2), c("R_d", 3)]]
            q_int = [[c("q_int", i * k + j) for j in range(k)] for i in range(k)]
            prior = [c("theta_prior", i) for i in range(k)]
            u_lo, u_hi = [c("u_min", 0), c("u_min", 1)], [c("u_max", 0), c("u_max", 1)]
            dt, decay, sigma_floor = c("dt"), c("decay"), c("sigma_floor")
            x_icr = c("x_icr")
            measured = (t > 0).astype(jnp.float32)
            vr0, vr1 = ref_ref[t, 0, :], ref_ref[t, 1, :]
            vd0, vd1 = ref_ref[t, 2, :], ref_ref[t, 3, :]
            # residual of the last interval (`magic_jax.residual.interval_residual`), zero before the first
            va0, va1 = 0.5 * (vp0 + v0), 0.5 * (vp1 + v1)
            y0 = measured * ((v0 - vp0) / dt - ((A[0][0] * va0 + A[0][1] * va1) + (B[0][0] * up0 + B[0][1] * up1)))
            y1 = measured * ((v1 - vp1) / dt - ((A[1][0] * va0 + A[1][1] * va1) + (B[1][0] * up0 + B[1][1] * up1)))
            Hm = [[measured * Hp[a][j] for j in range(k)] for a in range(n)]
            # the law (`eq:main_controller`)
            s0, s1 = v0 - vr0, v1 - vr1
            err = err + jnp.sqrt(s0 * s0 + s1 * s1)
            Bh = [[B[a][b] + sum(phi[a][b][j] * theta[j] for j in range(k)) for b in range(m)] for a in range(n)]
            r0 = k_d[0] * s0 + (A[0][0] * vr0 + A[0][1] * vr1) - vd0
            r1 = k_d[1] * s1 + (A[1][0] * vr0 + A[1][1] * vr1) - vd1
            x0, x1 = _solve_2x2(Bh[0][0], Bh[0][1], Bh[1][0], Bh[1][1], r0, r1, sigma_floor)
            u = [jnp.clip(-x0, u_lo[0], u_hi[0]), jnp.clip(-x1, u_lo[1], u_hi[1])]
            H = [[phi[a][0][j] * u[0] + phi[a][1][j] * u[1] for j in range(k)] for a in range(n)]
            # adaptation: exact predict, Kalman measurement update (Joseph form), tracking term
            theta_used = theta
            theta = [prior[j] + decay * (theta[j] - prior[j]) for j in range(k)]
            G = [[decay * decay * G[i][j] + q_int[i][j] for j in range(k)] for i in range(k)]
            GH = [[sum(G[i][l] * Hm[a][l] for l in range(k)) for a in range(n)] for i in range(k)]   # Gamma H^T
            S = [[sum(Hm[a][i] * GH[i][b] for i in range(k)) + R_d[a][b] for b in range(n)] for a in range(n)]
            det = S[0][0] * S[1][1] - S[0][1] * S[1][0]
            S_inv = [[S[1][1] / det, -S[0][1] / det], [-S[1][0] / det, S[0][0] / det]]
            K = [[GH[i][0] * S_inv[0][b] + GH[i][1] * S_inv[1][b] for b in range(n)] for i in range(k)]
            innov = [(y0, y1)[a] - sum(Hm[a][j] * theta[j] for j in range(k)) for a in range(n)]
            theta = [theta[i] + K[i][0] * innov[0] + K[i][1] * innov[1] for i in range(k)]
            I_KH = [[(1.0 if i == j else 0.0) - (K[i][0] * Hm[0][j] + K[i][1] * Hm[1][j]) for j in range(k)]
                    for i in range(k)]
            T1 = [[sum(I_KH[i][l] * G[l][j] for l in range(k)) for j in range(k)] for i in range(k)]
            KR = [[K[i][0] * R_d[0][b] + K[i][1] * R_d[1][b] for b in range(n)] for i in range(k)]
            G = [[sum(T1[i][l] * I_KH[j][l] for l in range(k)) + (KR[i][0] * K[j][0] + KR[i][1] * K[j][1])
                  for j in range(k)] for i in range(k)]
            G = [[0.5 * (G[i][j] + G[j][i]) for j in range(k)] for i in range(k)]
            Hs = [H[0][j] * s0 + H[1][j] * s1 for j in range(k)]
            theta = [theta[i] + dt * sum(G[i][j] * Hs[j] for j in range(k)) for i in range(k)]
            # the world: B = eta(centre cell) B_n, RK4 with u held
            eta = eta_ref[cell_of(fx, fy)]
            Bu0 = eta * (B_w[0][0] * u[0] + B_w[0][1] * u[1])
            Bu1 = eta * (B_w[1][0] * u[0] + B_w[1][1] * u[1])
            z = (px, py, psi, v0, v1)
            h = dt / substeps
            for _ in range(substeps):
                k1 = f(*z, Bu0, Bu1)
                k2 = f(*[zi + 0.5 * h * ki for zi, ki in zip(z, k1)], Bu0, Bu1)
                k3 = f(*[zi + 0.5 * h * ki for zi, ki in zip(z, k2)], Bu0, Bu1)
                k4 = f(*[zi + h * ki for zi, ki in zip(z, k3)], Bu0, Bu1)
                z = tuple(zi + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4) for zi, a1, a2, a3, a4 in zip(z, k1, k2, k3, k4))
            return (*z, v0, v1, u[0], u[1], H, theta, G, err, theta_used)

        px, py, psi = q0_ref[0, :], q0_ref[1, :], q0_ref[2, :]
        theta0 = [zeros + c0("theta0", j) for j in range(k)]
        G0 = [[zeros + c0("gamma0", i * k + j) for j in range(k)] for i in range(k)]
        H0 = [[zeros for _ in range(k)] for _ in range(n)]
        carry = (px, py, psi, zeros, zeros, zeros, zeros, zeros, zeros, H0, theta0, G0, zeros, theta0)
        out = jax.lax.fori_loop(0, steps, body, carry)
        theta, err, theta_last = out[10], out[12], out[13]
        for j in range(k):
            out_ref[j, :] = theta_last[j]
            out_ref[k + j, :] = theta[j]
        out_ref[2 * k, :] = err * c0("dt")

    return kernel


# --------------------------------------------------------------------------------------------- the entry point

def fused_monte_carlo(world, wp, cp, make_reference, keys, n_steps: int, *, block: int = 128, num_warps: int = 4,
                      chunk: int = 64, num_stages: int = 1, order: str | None = None,
                      tile: int | None = None, rounding: str = "half", padding: str | None = None,
                      interpret: bool | None = None) -> dict:
    """``monte_carlo(world, wp, cp, make_reference, keys, n_steps)``'s per-seed metrics from one fused kernel.

    Each key gives the start pose (``world.reset`` on the first half of ``split(key)``) and, through
    `magic_jax.rollout.draw_references`, the reference (a `magic_jax.reference.VelocityReference` of at least
    ``n_steps`` samples), as in ``seeded_rollout``. Returns {"theta": (N, k), the theta_hat of the last step (the
    trajectory's ``theta[:, -1]``); "theta_final": (N, k), after its update; "cumulative_error": (N,),
    `magic_jax.metrics.cumulative_error` of v against v_ref}.

    ``block``: seeds per kernel instance (a power of 2 >= 16; the seeds are padded to a multiple of it by repeating
    the last, whose outputs are dropped); ``num_warps``: Triton warps per instance; ``chunk``: the column tile of
    Phi's hidden layers (a power of 2 >= 16; hidden widths are padded to a multiple of it). ``num_stages``: Triton's
    software-pipelining depth (1: none); ``order``: how Phi's products are arranged (`_mlp_chunks`: "stream",
    "loop", "tiled", "transposed", "resident" or "flipped"; the same sums, the transposed orders with the first
    layer's bias inside its product); ``tile``: the tiled and transposed orders' output tile (a power of 2 >= 16;
    default ``chunk``); ``rounding`` (`ROUNDINGS`): where the TF32 products' operands are rounded, "kernel" (each
    once: the weights on the host, each activation where it is made), "half" (the same with half a TF32 ulp added
    in place of the rounding, the tensor cores dropping the low bits) or "xla" (XLA's pipeline, in every product);
    the same numbers on an H100/H200 (`_mlp_chunks`); ``padding`` (`PADDINGS`): the first hidden layer's width as
    whole chunks ("chunks") or whole chunks and a power of 2 >= 16 for the rest ("tail", the transposed orders
    only; None: `default_padding`). The defaults (128 seeds, 4 warps, chunks of 64, rounding="half", ``order=None``:
    resident for an MLP with two hidden layers whose first layer fits in 128 KB of shared memory, transposed for a
    wider one, stream for any other depth; the tail where the order takes it) were the fastest of the settings
    timed on H100s and H200s (BENCHMARKS.md, sixteenth to eighteenth sessions). ``interpret`` runs Pallas's
    interpreter (default: on a CPU), for
    tests. Call it with concrete params: it checks their values (`check_fusable`), then runs `fused_program`'s
    jitted program.
    """
    keys = check_keys(keys)
    program = fused_program(world, wp, cp, make_reference, n_steps, block=block, num_warps=num_warps, chunk=chunk,
                            num_stages=num_stages, order=order, tile=tile, rounding=rounding, padding=padding,
                            interpret=interpret)
    return program(wp, cp, keys)


def fused_program(world, wp, cp, make_reference, n_steps: int, *, block: int = 128, num_warps: int = 4,
                  chunk: int = 64, num_stages: int = 1, order: str | None = None, tile: int | None = None,
                  rounding: str = "half", padding: str | None = None, interpret: bool | None = None):
    """The jitted ``(wp, cp, keys) -> metrics`` of `fused_monte_carlo` after checking ``wp`` and ``cp`` (pass
    params with the same settings to it: it does not check them again). One program per world, reference maker,
    ``n_steps`` and kernel setting."""
    check_fusable(world, wp, cp)
    if not isinstance(block, (int, np.integer)) or block < 16 or block & (block - 1):
        raise ValueError(f"block must be a power of 2 >= 16, got {block}")
    if not isinstance(num_warps, (int, np.integer)) or num_warps < 1 or num_warps & (num_warps - 1):
        raise ValueError(f"num_warps must be a power of 2 >= 1, got {num_warps}")
    if not isinstance(chunk, (int, np.integer)) or chunk < 16 or chunk & (chunk - 1):
        raise ValueError(f"chunk must be a power of 2 >= 16, got {chunk}")
    if not isinstance(num_stages, (int, np.integer)) or num_stages < 1:
        raise ValueError(f"num_stages must be an integer >= 1, got {num_stages}")
    if order is None:   # the fastest measured for two hidden layers (BENCHMARKS.md, seventeenth and eighteenth)
        order = "stream"
        if len(cp.basis.hidden) == 2:   # resident if the first layer's chunks fit in 128 KB of shared memory
            width = _padded_width(cp.basis.hidden[0], chunk, padding in (None, "tail"))
            order = "resident" if 4 * width * block <= 128 * 1024 else "transposed"
    if order not in MLP_ORDERS:
        raise ValueError(f"order must be one of {MLP_ORDERS}, got {order!r}")
    tiled = order in TILED_ORDERS
    if tiled and len(cp.basis.hidden) != 2:
        raise ValueError(f"the {order} order needs an MLP with two hidden layers, got {len(cp.basis.hidden)}")
    if tile is not None and (not tiled or not isinstance(tile, (int, np.integer)) or tile < 16 or tile & (tile - 1)):
        raise ValueError(f"tile must be a power of 2 >= 16 and only with order 'tiled' or 'transposed', got {tile!r} "
                         f"with {order!r}")
    if rounding not in ROUNDINGS:
        raise ValueError(f"rounding must be one of {ROUNDINGS}, got {rounding!r}")
    padding = default_padding(order) if padding is None else padding
    if padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    if padding == "tail" and order not in TRANSPOSED_ORDERS:
        raise ValueError(f"padding 'tail' needs one of the orders {TRANSPOSED_ORDERS}, got {order!r}")
    if int(n_steps) < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    interpret = jax.default_backend() == "cpu" if interpret is None else bool(interpret)
    return _fused_program(world, make_reference, int(n_steps), int(block), int(num_warps), int(chunk),
                          int(num_stages), order, None if tile is None else int(tile), interpret, rounding, padding)


_PROGRAMS: dict = {}


def _fused_program(world, make_reference, n_steps, block, num_warps, chunk, num_stages, order, tile, interpret,
                   rounding, padding):
    key = (world, make_reference, n_steps, block, num_warps, chunk, num_stages, order, tile, interpret, rounding,
           padding)
    try:
        return _PROGRAMS[key]
    except TypeError:   # a reference maker that cannot be hashed: a program of its own, not cached
        key = None
    except KeyError:
        pass
    program = jax.jit(lambda wp, cp, keys: _fused_run(world, wp, cp, make_reference, keys, n_steps, block, num_warps,
                                                      chunk, num_stages, order, tile, interpret, rounding, padding))
    if key is not None:
        _PROGRAMS[key] = program
    return program


def _fused_run(world, wp, cp, make_reference, keys, n_steps, block, num_warps, chunk, num_stages, order, tile,
               interpret, rounding, padding):
    n_seeds = keys.shape[0]

    reference = draw_references(make_reference, keys)
    if type(reference) is not VelocityReference:
        raise ValueError(f"the fused closed loop needs a VelocityReference, got {type(reference).__name__}")
    if reference.v.shape[1] < n_steps:
        raise ValueError(f"the reference has {reference.v.shape[1]} samples, fewer than n_steps={n_steps}")
    q0 = jax.vmap(lambda key: world.reset(wp, jax.random.split(key)[0]).q)(keys)

    padded = -(-n_seeds // block) * block
    def pad(x):   # repeat the last seed up to a multiple of the block
        return jnp.concatenate([x, jnp.repeat(x[-1:], padded - n_seeds, axis=0)]) if padded > n_seeds else x

    q0 = jnp.zeros((4, padded), jnp.float32).at[:3].set(pad(q0.astype(jnp.float32)).T)
    ref = jnp.concatenate([reference.v[:, :n_steps], reference.v_dot[:, :n_steps]], axis=-1).astype(jnp.float32)
    ref = jnp.transpose(pad(ref), (1, 2, 0))                          # (T, 4, N): one row per step and channel
    basis, terrain = cp.basis, wp.terrain
    layers, e_mean, e_std, pads = _padded_network(basis, chunk, tile, transposed=order in TRANSPOSED_ORDERS,
                                                  tf32=rounding != "xla", tail=padding == "tail")
    feats = _feature_table(terrain, pads[0], basis.x_dim,
                           basis.x_dim + basis.feature_dim if order in TRANSPOSED_ORDERS else None)
    eta = jnp.asarray(terrain.eta, jnp.float32)[jnp.asarray(terrain.terrain_ids).reshape(-1)]
    offsets, consts = _constants(world, wp, cp)
    k = basis.n_theta
    out_rows = _pow2(2 * k + 1, 8)
    kernel = _make_kernel(steps=n_steps, k=k, pads=pads, chunk=chunk, activation=basis.activation,
                          offsets=offsets, map_shape=tuple(terrain.terrain_ids.shape), wrap=world.wrap_map,
                          substeps=world.substeps, block=block, order=order, tile=tile,
                          rounding="kernel" if interpret and rounding == "half" else rounding)

    whole = lambda x: pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)   # noqa: E731  every instance reads all of x
    zero = jnp.zeros((max(n_steps, pads[-2]),), jnp.int32)   # one 0 per step (and per tile), read in the loops
    inputs = [consts, zero, q0, ref, feats, eta, e_mean, e_std, *layers]
    in_specs = [whole(consts), whole(zero), pl.BlockSpec((4, block), lambda i: (0, i)),
                pl.BlockSpec((n_steps, 4, block), lambda i: (0, 0, i)), whole(feats), whole(eta), whole(e_mean),
                whole(e_std), *[whole(x) for x in layers]]
    params = {}
    if not interpret:
        if rounding != "xla":
            _register_tf32_dot_for_triton()
        from jax.experimental.pallas import triton as pl_triton
        params = {"compiler_params": pl_triton.CompilerParams(num_warps=num_warps, num_stages=num_stages)}
    out = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((out_rows, padded), jnp.float32),
                         grid=(padded // block,), in_specs=in_specs,
                         out_specs=pl.BlockSpec((out_rows, block), lambda i: (0, i)),
                         interpret=interpret, name="tracked_fused_closed_loop", **params)(*inputs)
    out = out[:, :n_seeds]
    return {"theta": out[:k].T, "theta_final": out[k:2 * k].T, "cumulative_error": out[2 * k]}
