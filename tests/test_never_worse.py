"""The ceiling and the never-worse-than-constant-Phi controllers (issue 13): the terrain-oracle basis, the
augmented and whitened bases, and the parameter projection."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.adaptation import project_theta
from magic_jax.basis import (AugmentedBasis, WhitenedBasis, constant_phi, control_matrix_correction, regressor,
                             regressor_information, terrain_oracle_basis, whitening_transform)
from magic_jax.networks import init_mlp_basis

B_N = jnp.array([[2.0, 2.0], [-3.0, 3.0]])


def mlp(key=0, feature_dim=5):
    return init_mlp_basis(jax.random.key(key), n=2, m=2, n_theta=6, x_dim=2, feature_dim=feature_dim, hidden=(16,))


def samples(key, rows=400, feature_dim=5):
    kx, ke, ku = jax.random.split(jax.random.key(key), 3)
    return (jax.random.normal(kx, (rows, 2)), jax.random.normal(ke, (rows, feature_dim)),
            jax.random.uniform(ku, (rows, 2), minval=-1.0, maxval=1.0))


def feature_world():
    """(world, params, A_n, B_n): the analytic tracked world on one terrain (eta 0.6) with random 5-d features."""
    from envs.terrain import TerrainMap
    from envs.tracked_analytic import TrackedAnalyticWorld
    from magic_jax.vehicle import nominal_matrices

    terrain = TerrainMap(terrain_ids=jnp.zeros((4, 4), jnp.int32),
                         features=jax.random.normal(jax.random.key(0), (4, 4, 5)), eta=jnp.array([0.6]),
                         cell_size=jnp.asarray(20.0), origin=jnp.full(2, -40.0))
    world = TrackedAnalyticWorld(dt=0.05, feature_dim=5, wrap_map=True)
    wp = world.default_params(terrain=terrain)
    A, B = nominal_matrices(wp.vehicle)
    return world, wp, A, B


def random_spd(key, k, scale=1.0):
    a = jax.random.normal(jax.random.key(key), (k, k))
    return scale * (a @ a.T / k + 0.1 * jnp.eye(k))


def test_oracle_basis_reproduces_the_true_control_matrix_on_every_terrain():
    eta = jnp.array([0.7, 1.0, 0.35])
    oracle = terrain_oracle_basis(B_N, eta)
    for j in range(3):
        B_hat = B_N + control_matrix_correction(oracle(jnp.zeros(2), jax.nn.one_hot(j, 3)), jnp.ones(4))
        np.testing.assert_allclose(B_hat, eta[j] * B_N, rtol=1e-6, atol=1e-6)


def test_oracle_world_features_are_the_terrain_one_hot_and_the_dynamics_are_unchanged():
    from envs.terrain import TerrainMap
    from envs.tracked_analytic import TrackedAnalyticWorld
    from experiments.sim_study import oracle_world

    ids = jnp.zeros((8, 8), jnp.int32).at[:, 4:].set(1)
    terrain = TerrainMap(terrain_ids=ids, features=jax.random.normal(jax.random.key(0), (8, 8, 5)),
                         eta=jnp.array([0.5, 1.0]), cell_size=jnp.asarray(1.0), origin=jnp.zeros(2))
    world = TrackedAnalyticWorld(dt=0.05, feature_dim=5)
    wp = world.default_params(terrain=terrain)
    ow, owp = oracle_world(world, wp)
    assert ow.feature_dim == 2
    state = world.reset(wp, jax.random.key(1)).replace(q=jnp.array([1.5, 4.0, 0.0]))
    np.testing.assert_array_equal(ow.observe(owp, state).features, jnp.array([1.0, 0.0]))
    # the oracle's B_hat with theta = 1 is the world's true B there
    from magic_jax.vehicle import nominal_matrices

    _, B = nominal_matrices(wp.vehicle)
    oracle = terrain_oracle_basis(B, owp.terrain.eta)
    B_hat = B + control_matrix_correction(oracle(None, ow.observe(owp, state).features), jnp.ones(4))
    np.testing.assert_allclose(B_hat, world.true_control_matrix(wp, state.q), rtol=1e-6)
    u = jnp.array([0.3, -0.2])
    np.testing.assert_array_equal(world.step(wp, state, u).q, ow.step(owp, state, u).q)


def test_augmented_basis_at_theta0_and_zero_is_the_dnn_basis():
    base = mlp()
    aug = AugmentedBasis(base, constant_phi())
    x, e, _ = samples(1, rows=5)
    theta0 = jax.random.normal(jax.random.key(2), (6,))
    pa, pb = jax.vmap(aug)(x, e), jax.vmap(base)(x, e)
    np.testing.assert_array_equal(pa[..., :6], pb)
    np.testing.assert_allclose(jnp.einsum("bnmk,k->bnm", pa, jnp.concatenate([theta0, jnp.zeros(4)])),
                               jnp.einsum("bnmk,k->bnm", pb, theta0), rtol=1e-6, atol=1e-7)
    assert aug.shape == (2, 2, 10) and aug.feature_dim == base.feature_dim


@pytest.mark.slow
def test_augmented_controller_without_adaptation_equals_the_dnn_controller_in_closed_loop():
    from magic_jax.control import make_controller
    from magic_jax.reference import random_velocity_reference
    from magic_jax.rollout import run_monte_carlo

    world, wp, A, B = feature_world()
    base, theta0 = mlp(), 0.1 * jnp.ones(6)
    gains = dict(k_d=[0.05, 0.1], gamma0=0.01, R=0.1, Q=1.0, lam=0.01, adapt=False)
    dnn = make_controller(A, B, 0.05, base, theta0=theta0, **gains)
    aug = make_controller(A, B, 0.05, AugmentedBasis(base, constant_phi()),
                          theta0=jnp.concatenate([theta0, jnp.zeros(4)]), **gains)
    keys = jnp.stack([jax.random.key(s) for s in range(3)])
    ref = lambda k: random_velocity_reference(k, 40, 0.05)  # noqa: E731
    a = run_monte_carlo(world, wp, dnn, ref, keys, 40)
    b = run_monte_carlo(world, wp, aug, ref, keys, 40)
    np.testing.assert_allclose(a.v, b.v, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-5, atol=1e-6)


def test_whitening_is_invertible_whitens_the_data_and_keeps_b_hat():
    base = mlp()
    x, e, u = samples(3)
    F = regressor_information(base, x, e, u)
    H = jax.vmap(lambda x, e, u: regressor(base(x, e), u))(x, e, u)
    np.testing.assert_allclose(F, jnp.einsum("bnk,bnj->kj", H, H) / x.shape[0], rtol=1e-4, atol=1e-6)
    T = whitening_transform(F, scale=2.0, ridge=0.0)
    np.testing.assert_allclose(T.T @ F @ T, 4.0 * jnp.eye(6), atol=2e-3)
    white = WhitenedBasis(base, T)
    theta = jax.random.normal(jax.random.key(4), (6,))
    theta_w = white.to_whitened(theta)
    np.testing.assert_allclose(T @ theta_w, theta, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(jnp.einsum("bnmk,k->bnm", jax.vmap(white)(x, e), theta_w),
                               jnp.einsum("bnmk,k->bnm", jax.vmap(base)(x, e), theta), rtol=1e-4, atol=1e-5)
    # the whitened regressor's information is isotropic
    np.testing.assert_allclose(regressor_information(white, x, e, u), 4.0 * jnp.eye(6), atol=2e-3)


def test_regressor_information_refuses_mismatched_rows():
    x, e, u = samples(0, rows=10)
    with pytest.raises(ValueError, match="same number"):
        regressor_information(constant_phi(), x, e, u[:5])


project = jax.jit(project_theta)


def in_set(theta, S, r, tol=1e-4):
    """theta (k,) or a batch (b, k) lies in {t : ||S t|| <= r}."""
    return bool(jnp.all(jnp.linalg.norm(jnp.atleast_2d(theta) @ S.T, axis=-1) <= r * (1 + tol)))


@pytest.mark.parametrize("seed,rows", [(0, 5), (1, 5), (2, 3), (3, 3), (4, 1)])
def test_projection_lands_in_the_set_and_is_the_gamma_metric_projection(seed, rows):
    k, r = 5, 0.7
    S = jax.random.normal(jax.random.key(seed), (rows, k))   # rows < k: a cylinder
    Gamma = random_spd(20 + seed, k)
    W = jnp.linalg.inv(Gamma)
    theta = 4.0 * jax.random.normal(jax.random.key(30 + seed), (k,))
    assert not in_set(theta, S, r)
    t = project(theta, Gamma, S, r)
    assert in_set(t, S, r)
    np.testing.assert_allclose(jnp.linalg.norm(S @ t), r, rtol=1e-3)   # on the boundary
    # feasible points: the projections of random points with the Euclidean metric, and random points inside
    qs = 0.5 * jax.random.normal(jax.random.key(40 + seed), (200, k))
    inside = jnp.linalg.norm(qs @ S.T, axis=-1) <= r
    qs = jnp.concatenate([jax.vmap(lambda q: project(q, jnp.eye(k), S, r))(qs[:20]), qs[inside]])
    assert in_set(qs, S, r)
    # variational inequality of the W-metric projection onto a convex set: (theta - t)^T W (q - t) <= 0 for q in it
    vi = jnp.einsum("k,kj,bj->b", theta - t, W, qs - t)
    assert float(vi.max()) <= 1e-3 * float(jnp.sqrt((theta - t) @ W @ (theta - t)))
    # non-expansive towards every point of the set in the Gamma^-1 metric (the Lyapunov argument)
    d0 = jnp.einsum("bk,kj,bj->b", qs - theta, W, qs - theta)
    d1 = jnp.einsum("bk,kj,bj->b", qs - t, W, qs - t)
    assert bool(jnp.all(d1 <= d0 * (1 + 1e-5)))


def test_projection_leaves_theta_inside_the_set_unchanged():
    S = jax.random.normal(jax.random.key(1), (4, 6))
    for s in range(10):
        theta = 0.05 * jax.random.normal(jax.random.key(s), (6,))
        assert in_set(theta, S, 1.0)
        np.testing.assert_array_equal(project(theta, random_spd(s, 6), S, 1.0), theta)


@pytest.mark.parametrize("basis", ["constant", "random"])
def test_control_matrix_projection_keeps_b_hat_away_from_singular(basis):
    from magic_jax.adaptation import control_matrix_projection_scale

    rho = 0.9
    sigma_n = float(jnp.linalg.svd(B_N, compute_uv=False).min())
    for s in range(12):
        phi = (constant_phi()(None, None) if basis == "constant"
               else jax.random.normal(jax.random.key(100 + s), (2, 2, 7)))
        theta = 5.0 * jax.random.normal(jax.random.key(s), (phi.shape[-1],))
        t = project(theta, random_spd(s, phi.shape[-1]), control_matrix_projection_scale(B_N, phi), rho)
        B_hat = B_N + control_matrix_correction(phi, t)
        assert float(jnp.linalg.svd(B_hat, compute_uv=False).min()) >= (1 - rho) * sigma_n * (1 - 1e-4)
    # every B = eta B_n with |eta - 1| <= rho / sqrt(n) is inside, so the truth is never cut off
    S = control_matrix_projection_scale(B_N, constant_phi()(None, None))
    assert in_set((0.4 - 1.0) * B_N.reshape(-1), S, rho)


def test_a_closed_loop_driven_towards_singular_b_hat_stays_bounded_and_recovers():
    """Constant Phi, full law, on a plant that loses its input gain for 20 s (eta 0.02: the adaptation drives
    B_hat towards singular) and then has eta 0.6 for 40 s. With the control-matrix projection sigma_min(B_hat)
    stays above (1 - rho) sigma_min(B_n) at every step, everything stays finite, and B_hat then converges to
    the truth and the velocity tracks again."""
    from envs.tracked_analytic import TrackedAnalyticWorld, uniform_terrain
    from magic_jax.control import control, init_controller, make_controller
    from magic_jax.reference import random_velocity_reference
    from magic_jax.vehicle import nominal_matrices

    dt, rho, n_steps, switch = 0.05, 0.9, 1200, 400
    world = TrackedAnalyticWorld(dt=dt)
    wp_lost, wp_back = (world.default_params(terrain=uniform_terrain(eta=e)) for e in (0.02, 0.6))
    A, B = nominal_matrices(wp_lost.vehicle)
    sigma_n = float(jnp.linalg.svd(B, compute_uv=False).min())
    ref = random_velocity_reference(jax.random.key(3), n_steps, dt)

    def run(projection_rho):
        cp = make_controller(A, B, dt, constant_phi(), k_d=[0.05, 0.1], gamma0=0.5, Q=1.0, R=0.1, lam=0.01,
                             projection_rho=projection_rho)

        def step(carry, k):
            ws, cs = carry
            wp = jax.tree.map(lambda a, b: jnp.where(k < switch, a, b), wp_lost, wp_back)
            sample = jax.tree.map(lambda a: a[k], ref)
            u, cs, info = control(cp, cs, world.observe(wp, ws), sample)
            ws = world.step(wp, ws, u)
            smin = jnp.linalg.svd(B + info.phi_theta, compute_uv=False).min()
            return (ws, cs), (smin, info.phi_theta, jnp.linalg.norm(world.observe(wp, ws).x - sample.v))

        init = (world.reset(wp_lost, jax.random.key(0)), init_controller(cp))
        return jax.jit(lambda: jax.lax.scan(step, init, jnp.arange(n_steps))[1])()

    smin_free, _, _ = run(jnp.inf)
    smin, dB, err = run(rho)
    assert float(smin_free[:switch].min()) < 0.1 * sigma_n           # the plant drives B_hat towards singular
    assert float(smin.min()) >= (1 - rho) * sigma_n * (1 - 1e-4)      # the projection holds at every step
    assert bool(jnp.all(jnp.isfinite(dB))) and bool(jnp.all(jnp.isfinite(err)))
    np.testing.assert_allclose(B + dB[-1], 0.6 * B, atol=0.1 * float(jnp.abs(B).max()))   # recovers the truth
    assert float(err[-200:].mean()) < 0.1 * float(err[switch:switch + 100].max())          # and tracks again


def test_projection_validation_names_the_field():
    from magic_jax.control import make_controller
    from magic_jax.validation import validate_controller

    cp = make_controller(jnp.diag(jnp.array([-2.0, -3.0])), B_N, 0.05, constant_phi(), k_d=[0.05, 0.1], gamma0=0.01,
                         Q=1.0, R=0.1, lam=0.01, projection_rho=1.5)
    with pytest.raises(ValueError, match="projection_rho"):
        validate_controller(cp)


def test_fitted_oracle_recovers_per_terrain_control_matrices():
    from magic_jax.basis import feature_linear_from_matrices, fit_feature_control_matrices

    rng = np.random.default_rng(0)
    C = rng.normal(size=(3, 2, 2))
    ids = rng.integers(0, 3, 600)
    E = np.eye(3)[ids]
    u = rng.uniform(-1, 1, (600, 2))
    y = np.einsum("bp,pnm,bm->bn", E, C, u)
    fit = fit_feature_control_matrices(E, u, y + 1e-3 * rng.normal(size=y.shape))
    np.testing.assert_allclose(fit, C, atol=5e-3)
    basis = feature_linear_from_matrices(fit)
    for j in range(3):
        np.testing.assert_allclose(control_matrix_correction(basis(None, jnp.eye(3)[j]), jnp.ones(4)), fit[j],
                                   rtol=1e-6)
        np.testing.assert_array_equal(control_matrix_correction(basis(None, jnp.eye(3)[j]), jnp.zeros(4)),
                                      jnp.zeros((2, 2)))


def test_basis_statistics_use_only_the_valid_steps_of_the_log():
    from experiments.harness import basis_statistics
    from magic_jax.dataset import DrivingLog

    x, e, u = samples(5, rows=60)
    log = DrivingLog(x=x.reshape(2, 30, 2), u=u.reshape(2, 30, 2), E=e.reshape(2, 30, 5), y=jnp.zeros((2, 30, 2)),
                     lengths=jnp.array([30, 10]))
    st = basis_statistics(constant_phi(), log, B_N)
    assert st.rows == 40
    keep = np.r_[np.arange(30), 30 + np.arange(10)]
    np.testing.assert_allclose(st.F_const, regressor_information(constant_phi(), x[keep], e[keep], u[keep]),
                               rtol=1e-5)
    np.testing.assert_allclose(st.F_dnn, st.F_const, rtol=1e-6)


def test_degradation_report_gives_the_extra_rows_of_every_run_that_ran_them():
    """The never-worse section of the degradation report: one per run that carried the extra rows (with the fault,
    without it), none for a run of the paper's rows only (here the box run)."""
    import numpy as np

    from experiments import harness, mjx_degradation

    rng = np.random.default_rng(0)

    def run(names):
        per_run = {n: rng.uniform(0.05, 0.2, 6) for n in names}
        st = {n: {"position_rmse_per_run": v.tolist()} for n, v in per_run.items()}
        return {"controllers": st, "reductions_vs_pd": harness.reductions_with_ceiling(per_run, "pd", "oracle_phi"),
                "reductions_vs_constant": harness.reductions_with_ceiling(per_run, "constant_phi", "oracle_phi")}

    paper = ("pd", "constant_phi", "dnn_phi")
    extra = (*paper, "constant_phi_proj", "dnn_phi_aug_proj")
    summary = {"scenarios": {"degraded": run((*extra, "oracle_phi")), "nominal": run(extra),
                             "degraded_box_limits": run(paper)}}
    text = "\n".join(mjx_degradation._never_worse_text(summary))
    assert "(with the fault)" in text and "(without the fault)" in text and "box)" not in text
    assert text.count("`oracle_phi` is the ceiling") == 1 and text.count("Against constant Phi:") == 2


def test_dnn_controllers_share_the_whitened_program_with_the_same_runs():
    """Where the whitened controllers run, experiments.gains gives the DNN ones WhitenedBasis(basis, I): Phi I is
    Phi exactly, and DNN Phi and its whitened form become one compiled loop."""
    from experiments import gains as paper_gains
    from experiments.harness import BasisStatistics
    from magic_jax import rollout
    from magic_jax.reference import random_velocity_reference

    base = mlp()
    x, e, u = samples(5, rows=50)
    eye = WhitenedBasis(base, jnp.asarray(np.eye(6), jnp.float32))
    np.testing.assert_array_equal(jax.vmap(eye)(x, e), jax.vmap(base)(x, e))       # bit for bit

    world, wp, A, B = feature_world()
    info = {"theta_converged": 0.1 * np.ones(6), "theta_r": np.zeros(6)}
    F = np.asarray(regressor_information(base, x, e, u))
    stats = BasisStatistics(F_dnn=F, F_const=np.asarray(regressor_information(constant_phi(), x, e, u)), rows=50)
    adaptation = {"law": "full", "gamma_sign": -1.0, "discretisation": "exact"}
    table = paper_gains.table("sim")
    alone = paper_gains.tracked_controllers(table, A, B, 0.05, adaptation, ("dnn_phi",), basis=base, info=info)
    shared = paper_gains.tracked_controllers(table, A, B, 0.05, adaptation, ("dnn_phi", "dnn_phi_white"),
                                             basis=base, info=info, stats=stats)
    assert alone["dnn_phi"].basis is base                    # nothing changes where no whitened controller runs
    assert rollout.node_classes((wp, shared["dnn_phi"])) == rollout.node_classes((wp, shared["dnn_phi_white"]))
    keys = jnp.stack([jax.random.key(s) for s in range(2)])
    ref = lambda k: random_velocity_reference(k, 30, 0.05)  # noqa: E731
    a = rollout.run_monte_carlo(world, wp, alone["dnn_phi"], ref, keys, 30)
    b = rollout.run_monte_carlo(world, wp, shared["dnn_phi"], ref, keys, 30)
    for p, q in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(p), np.asarray(q))
