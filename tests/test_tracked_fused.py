"""The fused GPU closed loop (envs.tracked_fused) computes what monte_carlo computes: checked by Pallas's interpreter
on the CPU against the library's loop, on the bench's DNN problem and on a variant that takes its other branches
(border clipping, x_icr, saturated inputs, another activation and depth, a law whose model differs from the
world); its 2 x 2 solve against the library's; its Triton lowering; its refusals."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.terrain import TerrainMap, block_layout, relayout
from envs.tracked_analytic import TrackedAnalyticWorld
from envs.tracked_fused import _fused_program, _solve_2x2, check_fusable, fused_monte_carlo
from experiments.bench_rollout import Problem
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.laws import _regularised_solve_2x2
from magic_jax.metrics import cumulative_error_curve
from magic_jax.networks import init_mlp_basis
from magic_jax.reference import random_velocity_reference
from magic_jax.rollout import monte_carlo
from magic_jax.vehicle import VehicleParams, nominal_matrices


def _library(world, wp, cp, make_reference, keys, steps):
    """The library's loop one step longer than the fused one (its theta at ``steps`` is the fused theta_final),
    and its cumulative error over the first ``steps`` steps."""
    traj = jax.jit(lambda wp, cp, k: monte_carlo(world, wp, cp, make_reference, k, steps + 1))(wp, cp, keys)
    return traj, cumulative_error_curve(traj.v, traj.v_ref, world.dt)[:, steps - 1]


def _assert_same(out, traj, err, steps):
    theta, final = np.asarray(traj.theta[:, steps - 1]), np.asarray(traj.theta[:, steps])
    np.testing.assert_allclose(out["theta"], theta, rtol=0, atol=2e-5 * np.abs(theta).max())
    np.testing.assert_allclose(out["theta_final"], final, rtol=0, atol=2e-5 * np.abs(final).max())
    np.testing.assert_allclose(out["cumulative_error"], err, rtol=2e-5)
    # theta adapted, differently per seed, so the comparison covers the adaptation
    assert np.abs(theta - np.asarray(traj.theta[:, 0])).max() > 1e-3
    assert np.asarray(theta).std(axis=0).max() > 1e-4


def test_fused_loop_equals_monte_carlo_on_the_bench_problem():
    """20 seeds (two kernel instances of 16, the second padded) x 40 steps of the bench's DNN loop, started across
    the wrapped map's x seam (a 60 m x 30 m map, so x and y fold differently) and a row of terrain blocks."""
    problem = Problem("dnn", steps=41)
    wp = problem.wp.replace(start_box=jnp.array([-1.0, 1.0, 6.5, 8.5]))
    keys = problem.keys(20)
    traj, err = _library(problem.world, wp, problem.cp, problem.make_reference, keys, 40)
    assert (np.asarray(traj.pose[:, :40, 0]) < 0).any()                  # positions that wrap
    out = fused_monte_carlo(problem.world, wp, problem.cp, problem.make_reference, keys, 40, block=16,
                            rounding="xla")   # the interpreter's products in float32 (TF32: the next tests)
    _assert_same(out, traj, err, 40)
    assert out["theta"].shape == (20, 4) and out["cumulative_error"].shape == (20,)


class _Ref:
    def __init__(self, steps, dt):
        self.steps, self.dt = steps, dt

    def __call__(self, key):   # not from rest: v_ref[0] != 0, so step 0's tracking error counts
        return random_velocity_reference(key, self.steps, self.dt, v_range=(0.3, 1.5), omega_range=(-1.0, 1.0),
                                         start_from_rest=False)

    def __eq__(self, other):
        return type(other) is type(self) and (other.steps, other.dt) == (self.steps, self.dt)

    def __hash__(self):
        return hash((self.steps, self.dt))


def test_fused_loop_equals_monte_carlo_on_a_variant():
    """No wrap (starts at the map's edge, so positions leave it and read the border), x_icr != 0, a coupled
    non-symmetric law model that differs from the world's, R not a multiple of I, theta_prior != theta0, u_max
    clipping, x_mean != 0, a reference that does not start from rest; tanh with three hidden layers (random biases)
    in tiles of 16 columns (the first streamed into the second, then a layer of tiles)."""
    steps, dt = 40, 0.05
    world = TrackedAnalyticWorld(dt=dt, feature_dim=6, wrap_map=False)
    ids = block_layout((8, 12), (2, 3), 3)
    tiles = jax.random.normal(jax.random.key(3), (3, 4, 4, 6))
    base = TerrainMap(terrain_ids=ids, features=jnp.zeros((8, 12, 6)), eta=jnp.array([0.5, 1.0, 0.3]),
                      cell_size=jnp.asarray(0.5), origin=jnp.array([-1.0, -2.0]))
    terrain = relayout(base, ids, tiles)
    wp = world.default_params(terrain=terrain, vehicle=VehicleParams(x_icr=0.1)).replace(
        start_box=jnp.array([-1.5, 0.0, -2.5, -1.0]))
    basis = init_mlp_basis(jax.random.key(4), n=2, m=2, n_theta=3, x_dim=2, feature_dim=6, hidden=(40, 24, 20),
                           activation="tanh", x_mean=jnp.array([0.4, -0.2]))
    A, B = nominal_matrices(wp.vehicle)
    A = 0.9 * A + jnp.array([[0.0, 0.3], [-0.1, 0.0]])
    B = 1.2 * B + jnp.array([[0.0, 0.4], [-0.2, 0.0]])
    cp = make_controller(A, B, dt, basis, k_d=[0.5, 0.8], gamma0=0.05, Q=[0.5, 1.0, 2.0],
                         R=np.array([[0.2, 0.05], [0.05, 0.1]]), lam=0.05, theta0=jnp.array([0.3, -0.2, 0.1]),
                         theta_prior=jnp.zeros(3), u_max=0.6)
    cp = _with_random_biases(cp, seed=4)                                    # biases in all four layers
    keys = jax.random.split(jax.random.key(5), 17)
    make_reference = _Ref(steps + 1, dt)
    traj, err = _library(world, wp, cp, make_reference, keys, steps)
    assert np.asarray(traj.saturated).any()                                  # the limits clip u somewhere
    x = np.asarray(traj.pose[..., 0]) - (-1.0)
    assert (x < 0).any()                                                    # and the robots leave the map
    out = fused_monte_carlo(world, wp, cp, make_reference, keys, steps, block=16, chunk=16,   # 3 x 2, then 2 x 2 tiles
                            rounding="xla")
    # (order None: stream, the MLP has three hidden layers)
    _assert_same(out, traj, err, steps)


def test_solve_2x2_equals_the_library_solve():
    """The kernel's scalar closed form against `magic_jax.laws._regularised_solve_2x2`, on random matrices and on
    singular, zero and near-singular ones (where the floor acts)."""
    rng = np.random.default_rng(0)
    M = rng.normal(size=(200, 2, 2)).astype(np.float32)
    M[0] = 0
    M[1] = [[1.0, 2.0], [2.0, 4.0]]
    M[2] = [[1e3, 0], [0, 1.2e-3]]
    M[3] = [[1e-4, 0], [0, -2e-4]]
    r = rng.normal(size=(200, 2)).astype(np.float32)
    want = jax.vmap(lambda m, v: _regularised_solve_2x2(m, v, 1e-3)[0])(M, r)
    got = _solve_2x2(M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1], r[:, 0], r[:, 1], 1e-3)
    got, want = np.stack(got, -1), np.asarray(want)
    scale = np.abs(want).max(axis=-1, keepdims=True)
    assert np.all(np.abs(got - want) <= 2e-5 * scale), np.abs(got - want).max()
    assert scale[0] > 100 and scale[1] > 100    # the floor acts: 1 / 1e-3 along the singular directions


@pytest.mark.parametrize("order,stages,tile,padding", [("stream", 1, None, "chunks"), ("loop", 2, None, "chunks"),
                                                       ("tiled", 1, 128, "chunks"), ("transposed", 1, 64, "chunks"),
                                                       ("resident", 1, 64, "tail"), ("flipped", 1, 64, "tail")])
def test_the_kernel_lowers_to_triton(order, stages, tile, padding):
    """The GPU form (no interpreter) lowers to a Triton kernel in every order of Phi's products: every operation of
    the step has a Triton rule (cross-platform lowering on this CPU; the GPU's compiler takes it from there)."""
    problem = Problem("dnn", steps=8)
    program = _fused_program(problem.world, problem.make_reference, 8, 128, 4, 32, stages, order, tile, False,
                             "half" if padding == "tail" else "kernel", padding)
    text = program.trace(problem.wp, problem.cp, problem.keys(256)).lower(lowering_platforms=("cuda",)).as_text()
    assert "__gpu$xla.gpu.triton" in text


@pytest.mark.parametrize("rounding", ["kernel", "half", "xla"])
def test_the_products_are_marked_rounded_only_when_the_kernel_rounds(rounding):
    """rounding="kernel" and "half": every product in the Triton IR carries ``tf32_arguments_rounded``, so XLA's
    pipeline does not round its operands again (`envs.tracked_fused._register_tf32_dot_for_triton`); "xla": none
    does. "half" adds half a TF32 ulp without `_round_tf32`'s mask (0xFFFFE000, -8192 as an i32). And
    experiments.fused_sass's copy of XLA's rounding pass rounds exactly the unmarked products' operands."""
    from experiments.fused_sass import triton_ir, xla_ttir

    with jax.default_matmul_precision("default"):   # the suite's is "highest" (conftest), whose products are not TF32
        ir = triton_ir("128x4x64-transposed64-" + rounding, steps=4)[0]
    dots = ir.count("tt.dot ")
    assert dots == 9     # per step: the 4 x 2 products of the tile loop and the output layer's
    marked = ir.count("tf32_arguments_rounded")
    assert marked == (0 if rounding == "xla" else dots)
    masks = ir.count("arith.constant dense<-8192>") + ir.count("arith.constant -8192")
    assert (masks > 0) == (rounding == "kernel"), masks
    assert xla_ttir(ir).count("cvt.rna.tf32.f32") == 2 * (dots - marked)


def test_round_tf32_rounds_to_nearest_with_ties_away_from_zero():
    """`_round_tf32` (the kernel's and the host's TF32 rounding) against float64 arithmetic on normal numbers of
    every scale, on exact ties, and on zeros and infinities: what cvt.rna.tf32.f32 gives."""
    from envs.tracked_fused import _round_tf32

    rng = np.random.default_rng(0)
    x = (rng.normal(size=20000) * 10.0 ** rng.uniform(-30, 30, 20000)).astype(np.float32)
    ties = (np.float32(1.0) + np.float32(2.0 ** -11) * np.arange(1, 200, 2, dtype=np.float32)) \
        * np.where(np.arange(100) % 2, 1, -1).astype(np.float32)          # (1 + odd / 2^11): halfway between TF32s
    x = np.concatenate([x, ties])
    m, e = np.frexp(x.astype(np.float64))
    want = (np.sign(m) * np.floor(np.abs(m) * 2.0 ** 11 + 0.5) * 2.0 ** -11 * 2.0 ** e).astype(np.float32)
    got = np.asarray(_round_tf32(jnp.asarray(x)))
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
    assert np.all(np.abs(got[-100:]) > np.abs(x[-100:]))                    # ties away from zero
    assert np.all(np.asarray(_round_tf32(jnp.asarray(got))) == got)          # rounding twice changes nothing
    special = np.array([0.0, -0.0, np.inf, -np.inf], np.float32)
    np.testing.assert_array_equal(np.asarray(_round_tf32(jnp.asarray(special))).view(np.uint32),
                                  special.view(np.uint32))


def _with_random_biases(cp, seed=3):
    """cp with biases of std 0.3 in every layer of its MLP (init_mlp_basis's are zero, which would hide a bias added
    twice, in the wrong place or not at all)."""
    params = dict(cp.basis.params)
    for i, key in enumerate(jax.random.split(jax.random.key(seed), len(params))):
        layer = dict(params[f"dense_{i}"])
        layer["bias"] = 0.3 * jax.random.normal(key, layer["bias"].shape)
        params[f"dense_{i}"] = layer
    return cp.replace(basis=cp.basis.replace(params=params))


def test_the_orders_of_phis_products_agree():
    """"loop" and "tiled" make the same sums in the same order as "stream", biases included, and "resident" those of
    "transposed", as does "flipped" with the first layer padded to whole chunks and a tail (200 units: 6 x 32 + 16,
    not 224) and rounding="half" (`_round_tf32` in the interpreter): bit-identical in the interpreter (a wider
    output tile than the chunk is checked against the library in the transposed order's test)."""
    problem = Problem("dnn", steps=13)
    world, wp, ref = problem.world, problem.wp, problem.make_reference
    cp = _with_random_biases(problem.cp)
    keys = problem.keys(16)
    run = lambda rounding="kernel", **kw: fused_monte_carlo(   # noqa: E731  operands rounded to TF32, as by default
        world, wp, cp, ref, keys, 12, block=16, chunk=32, rounding=rounding, **kw)
    stream = run(order="stream")
    for kwargs in (dict(order="loop"), dict(order="tiled")):
        out = run(**kwargs)
        for name in stream:
            np.testing.assert_array_equal(out[name], stream[name], err_msg=f"{kwargs} {name}")
    # "resident" makes the transposed order's sums, its first layer once per step: bit-identical to it
    transposed = run(order="transposed", tile=64)
    for kwargs in (dict(order="resident"), dict(order="flipped", padding="tail", rounding="half")):
        out = run(tile=64, **kwargs)
        for name in transposed:
            np.testing.assert_array_equal(out[name], transposed[name], err_msg=f"{kwargs} {name}")


def test_the_transposed_order_equals_monte_carlo():
    """The transposed order (W^T z^T, the first layer's bias folded into W0^T as hi + lo columns against inputs of
    1) on the bench problem with random biases in every layer (the bench's are zero): chunks of 32 with output tiles
    of 64 (the second layer padded to a multiple of the tile, 256, not of the chunk; the bench problem's test runs
    the default setting, 64 and 64). The interpreter multiplies in float32, so this checks that hi + lo make the
    bias, not the TF32 rounding the split is for."""
    problem = Problem("dnn", steps=25)
    world, wp, cp, ref = problem.world, problem.wp, problem.cp, problem.make_reference
    cp = _with_random_biases(cp)
    keys = problem.keys(24)
    traj, err = _library(world, wp, cp, ref, keys, 24)
    out = fused_monte_carlo(world, wp, cp, ref, keys, 24, block=16, chunk=32, order="transposed", tile=64,
                            rounding="xla")
    _assert_same(out, traj, err, 24)
    # rounding="kernel": the products' operands rounded to TF32 in the kernel, exact products in the interpreter,
    # so TF32's error and no more (theta 1.2e-4 of its scale, the cumulative error 7e-4 when written)
    tf32 = fused_monte_carlo(world, wp, cp, ref, keys, 24, block=16, chunk=32, order="transposed", tile=64,
                             rounding="kernel")
    theta = np.asarray(traj.theta[:, 23])
    d_theta = np.abs(tf32["theta"] - theta).max() / np.abs(theta).max()
    d_err = np.abs(tf32["cumulative_error"] / err - 1).max()
    assert 1e-6 < d_theta < 1e-3 and 1e-6 < d_err < 5e-3, (d_theta, d_err)


def test_refusals():
    problem = Problem("dnn", steps=8)
    world, wp, cp, ref = problem.world, problem.wp, problem.cp, problem.make_reference
    keys = problem.keys(4)
    cases = [
        (dict(world=TrackedAnalyticWorld(dt=0.05, integrator="euler", feature_dim=40, wrap_map=True)), "integrator"),
        (dict(wp=wp.replace(obs_noise_std=jnp.array([0.01, 0.0]))), "noise"),
        (dict(cp=cp.replace(basis=constant_phi())), "basis"),
        (dict(cp=cp.replace(config=cp.config.replace(law="diagonal"))), "law"),
        (dict(cp=cp.replace(config=cp.config.replace(enabled=jnp.asarray(False)))), "adaptation"),
        (dict(cp=cp.replace(adaptation=cp.adaptation.replace(gamma_max=jnp.asarray(5.0)))), "gamma_max"),
        (dict(cp=cp.replace(adaptation=cp.adaptation.replace(projection_rho=jnp.asarray(0.5)))), "projection"),
        (dict(cp=cp.replace(lpf_alpha=jnp.asarray(0.5))), "lpf_alpha"),
        (dict(cp=cp.replace(config=cp.config.replace(gamma_sign=1))), "gamma_sign"),
        (dict(cp=cp.replace(config=cp.config.replace(discretisation="euler"))), "discretisation"),
        (dict(cp=cp.replace(basis=init_mlp_basis(jax.random.key(0), n=2, m=2, n_theta=4, x_dim=3, feature_dim=40,
                                                 hidden=(8,)))), "x_dim"),
        (dict(cp=cp.replace(basis=init_mlp_basis(jax.random.key(0), n=2, m=2, n_theta=4, x_dim=2, feature_dim=39,
                                                 hidden=(8,)))), "feature_dim"),
        (dict(cp=cp.replace(dt=jnp.asarray(0.04))), "dt"),                         # the world steps 0.05
        (dict(cp=cp.replace(law=cp.law.replace(k_d=jnp.asarray(0.05)))), "k_d"),    # a hand-built law
        (dict(world=type("Sub", (TrackedAnalyticWorld,), {})(dt=0.05, feature_dim=40, wrap_map=True)), "itself"),
    ]
    for change, word in cases:
        args = dict(world=world, wp=wp, cp=cp)
        args.update(change)
        with pytest.raises(ValueError, match=word):
            check_fusable(**args)
    for kwargs, word in [(dict(block=48), "block"), (dict(block=8), "block"), (dict(num_warps=3), "num_warps"),
                         (dict(chunk=24), "chunk"), (dict(num_stages=0), "num_stages"), (dict(order="ring"), "order"),
                         (dict(tile=48, order="tiled"), "tile"), (dict(tile=64, order="stream"), "tile"),
                         (dict(rounding="bf16"), "rounding"), (dict(padding="wide"), "padding"),
                         (dict(padding="tail", order="stream"), "padding")]:
        with pytest.raises(ValueError, match=word):
            fused_monte_carlo(world, wp, cp, ref, keys, 8, **kwargs)
    deep = cp.replace(basis=init_mlp_basis(jax.random.key(0), n=2, m=2, n_theta=4, x_dim=2, feature_dim=40,
                                           hidden=(16, 16, 16)))
    with pytest.raises(ValueError, match="two hidden layers"):
        fused_monte_carlo(world, wp, deep, ref, keys, 8, order="tiled")
    with pytest.raises(ValueError, match="outside jit"):
        jax.jit(lambda wp: check_fusable(world, wp, cp))(wp)
    with pytest.raises(ValueError, match="n_steps"):
        fused_monte_carlo(world, wp, cp, ref, keys, 0)
    with pytest.raises(ValueError, match="samples"):
        fused_monte_carlo(world, wp, cp, ref, keys, 9)


def test_bench_settings_parse():
    """bench_rollout's ``dnn_fused:SETTING`` strings: missing fields from the default, an order with an optional
    tile, and a clear error for anything else."""
    from experiments.bench_rollout import FUSED_DEFAULT, parse_phi

    assert parse_phi("dnn_fused") == ("dnn_fused", FUSED_DEFAULT)
    assert parse_phi("dnn_fused:64x8") == ("dnn_fused", (64, 8) + FUSED_DEFAULT[2:])
    assert parse_phi("dnn_fused:128x4x32")[1][3:] == FUSED_DEFAULT[3:]
    assert FUSED_DEFAULT == (128, 4, 64, 1, "resident", None, "half", None)   # None: the order's padding
    assert parse_phi("dnn_fused:128x4x32x2-loop")[1] == (128, 4, 32, 2, "loop", None, "half", None)
    assert parse_phi("dnn_fused:128x4x64-transposed64")[1] == (128, 4, 64, 1, "transposed", 64, "half", None)
    assert parse_phi("dnn_fused:128x4x32-tiled-kernel")[1] == (128, 4, 32, 1, "tiled", None, "kernel", None)
    assert parse_phi("dnn_fused:128x4x64-resident64-kernel")[1] == (128, 4, 64, 1, "resident", 64, "kernel", None)
    assert parse_phi("dnn_fused:128x4-xla")[1] == (128, 4) + FUSED_DEFAULT[2:6] + ("xla", None)
    assert parse_phi("dnn_fused:128x4x64-flipped64-half-tail")[1] == (128, 4, 64, 1, "flipped", 64, "half", "tail")
    assert parse_phi("dnn_fused:128x4x64-resident64-chunks")[1] == (128, 4, 64, 1, "resident", 64, "half",
                                                                    "chunks")
    assert parse_phi("dnn") == ("dnn", None)
    for bad in ("dnn_fused:128", "dnn_fused:128x4-ring", "dnn_fused:128x4-loop64", "dnn_fused:axb", "dnn:128x4",
                "dnn_fused:128x4-xla-tiled", "dnn_fused:128x4-tiled-stream", "dnn_fused:128x4-tiled-bf16",
                "dnn_fused:128x4-tail-xla"):
        with pytest.raises(ValueError):
            parse_phi(bad)


def test_fused_sass_counts_the_time_loop_with_its_inner_loop_per_trip():
    """experiments.fused_sass's SASS count: the outermost backward branch's body, the innermost's counted per trip
    (a made-up listing: 4 instructions before the loops, a time loop of 3 + an inner loop of 2)."""
    from experiments.fused_sass import sass_per_step

    def ins(addr, text):
        return f"        /*{addr:04x}*/                   {text} ;   /* 0x0 */"

    lines = [ins(0x0000, "MOV R1, R2"), ins(0x0010, "MOV R1, R2"), ins(0x0020, "MOV R1, R2"), ins(0x0030, "MOV R1, R2")]
    lines += [ins(0x1000, "FADD R1, R2, R3"), ins(0x1010, "@P0 HGMMA.64x128x8 R0, gdesc"),
              ins(0x1020, "FMUL R1, R2, R3")]
    lines += [ins(0x1400, "FFMA R1, R2, R3, R4"), ins(0x1410, "@P1 BRA 0x1000")]   # inner: 0x1000 .. 0x1410
    lines += [ins(0x2000, "IADD3 R1, R2, R3, RZ"), ins(0x2010, "@P2 BRA 0x800")]   # outer: 0x800 .. 0x2010
    counts = sass_per_step("\n".join(lines), trips=4)
    assert counts["FADD"] == 4 and counts["HGMMA"] == 4 and counts["FFMA"] == 4 and counts["BRA"] == 5
    assert counts["IADD3"] == 1 and "MOV" not in counts
    with pytest.raises(ValueError, match="no loop"):
        sass_per_step(ins(0, "MOV R1, R2"), trips=1)
