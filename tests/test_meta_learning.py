"""Algorithm 1: ridge theta* (`eq:theta-for-window`), its gradient, the window cost (`eq:training-objective`)
in the direct and prefix-sum formulations, window sampling, spectral normalisation, and a synthetic
end-to-end training run."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax import dataset, meta_learning as ml, networks


def small_config(**kw):
    base = dict(steps=20, hidden=(32, 32), window_min_s=1.2, window_max_s=6.0, chunk_s=12.0, chunks_per_step=4,
                batch_windows=32, val_windows=64, log_every=10, eval_every=10, checkpoint_every=10)
    base.update(kw)
    return ml.TrainConfig(**base)


@pytest.fixture(scope="module")
def small_log():
    log, _, truth = dataset.synthetic_log(jax.random.key(3), num_trajectories=3, num_steps=1500, feature_dim=5)
    return log, truth


# ----------------------------------------------------------------------------------------------------
# Ridge solution and its gradient


def augmented_lstsq(H, y, lam, theta_r):
    """theta* as the least-squares solution of [H; sqrt(lam) I] theta = [y; sqrt(lam) theta_r] (float64)."""
    H, y = np.asarray(H, np.float64), np.asarray(y, np.float64)
    k = H.shape[-1]
    M = np.concatenate([H.reshape(-1, k), np.sqrt(lam) * np.eye(k)])
    rhs = np.concatenate([y.reshape(-1), np.sqrt(lam) * np.asarray(theta_r, np.float64)])
    return np.linalg.lstsq(M, rhs, rcond=None)[0]


@pytest.mark.parametrize("T,n,k,lam", [(60, 2, 4, 0.1), (5, 3, 6, 0.1), (40, 1, 3, 2.0)])
def test_ridge_theta_equals_lstsq_on_augmented_system(T, n, k, lam):
    rng = np.random.default_rng(T + n + k)
    H = rng.normal(size=(T, n, k))
    y = rng.normal(size=(T, n))
    theta_r = rng.normal(size=k)
    want = augmented_lstsq(H, y, lam, theta_r)
    HtH, Hty, _ = ml.window_statistics(jnp.asarray(H, jnp.float32), jnp.asarray(y, jnp.float32))
    got = ml.ridge_theta(HtH, Hty, lam, jnp.asarray(theta_r, jnp.float32))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    with jax.enable_x64(True):
        HtH, Hty, _ = ml.window_statistics(jnp.asarray(H), jnp.asarray(y))
        np.testing.assert_allclose(ml.ridge_theta(HtH, Hty, lam, jnp.asarray(theta_r)), want, rtol=1e-10, atol=1e-12)


def test_ridge_theta_batched_and_underdetermined():
    """Batched over windows, and unique even when a window has fewer equations than unknowns (T n < k)."""
    rng = np.random.default_rng(0)
    H = rng.normal(size=(6, 1, 2, 5))  # 6 windows of one step: 2 equations, 5 unknowns
    y = rng.normal(size=(6, 1, 2))
    stats = jax.vmap(ml.window_statistics)(jnp.asarray(H, jnp.float32), jnp.asarray(y, jnp.float32))
    got = ml.ridge_theta(stats[0], stats[1], 0.1, jnp.ones(5))
    for i in range(6):
        np.testing.assert_allclose(got[i], augmented_lstsq(H[i], y[i], 0.1, np.ones(5)), rtol=1e-4, atol=1e-5)


def _window_problem(key=0):
    basis = networks.init_mlp_basis(jax.random.key(key), n=2, m=3, n_theta=3, x_dim=2, feature_dim=3,
                                    hidden=(8, 8), activation="tanh")
    rng = np.random.default_rng(key)
    x, u, E, y = (rng.normal(size=(30, d)) for d in (2, 3, 3, 2))
    return basis, x, u, E, y


def test_grad_through_ridge_solve_matches_central_differences():
    """jax.grad of J(w) = sum ||y - H(w) theta*(w)||^2, theta* from the Cholesky solve, vs central differences."""
    with jax.enable_x64(True):
        basis, x, u, E, y = _window_problem()
        basis = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), basis)
        theta_r = jnp.ones(3)

        def J(params):
            b = basis.replace(params=params)
            H = ml.regressors(b, jnp.asarray(x), jnp.asarray(u), jnp.asarray(E))
            HtH, Hty, _ = ml.window_statistics(H, jnp.asarray(y))
            return ml.window_cost(H, jnp.asarray(y), ml.ridge_theta(HtH, Hty, 0.1, theta_r))

        J = jax.jit(J)
        params = basis.params
        grad = jax.jit(jax.grad(J))(params)
        leaves, treedef = jax.tree.flatten(params)
        rng = np.random.default_rng(1)
        for _ in range(3):
            v = jax.tree.unflatten(treedef, [jnp.asarray(rng.normal(size=l.shape)) for l in leaves])
            eps = 1e-6
            plus = J(jax.tree.map(lambda p, d: p + eps * d, params, v))
            minus = J(jax.tree.map(lambda p, d: p - eps * d, params, v))
            fd = (plus - minus) / (2 * eps)
            analytic = sum(jnp.vdot(g, d) for g, d in zip(jax.tree.leaves(grad), jax.tree.leaves(v)))
            np.testing.assert_allclose(analytic, fd, rtol=1e-6)
        # the gradient is not the one with theta* held fixed: the solve contributes
        theta_fixed = jax.lax.stop_gradient
        def J_fixed(p):
            b = basis.replace(params=p)
            H = ml.regressors(b, jnp.asarray(x), jnp.asarray(u), jnp.asarray(E))
            HtH, Hty, _ = ml.window_statistics(H, jnp.asarray(y))
            return ml.window_cost(H, jnp.asarray(y), theta_fixed(ml.ridge_theta(HtH, Hty, 0.1, theta_r)))
        g_fixed = jax.jit(jax.grad(J_fixed))(params)
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(g_fixed)))
        assert diff > 1e-3


# ----------------------------------------------------------------------------------------------------
# Direct vs prefix-sum formulations


def _costs_both_ways(basis, log, config, key, K=48, n_chunks=3):
    prep = ml.prepare(config, log)
    k_chunk, k_win = jax.random.split(key)
    chunks = ml.sample_chunks(k_chunk, prep.train_offset, prep.train_length, n_chunks, prep.chunk_len)
    cw = ml.sample_windows_in_chunks(k_win, chunks.length, K, prep.l_min, prep.l_max)
    data = ml.gather(prep.arrays, chunks.traj, chunks.start, prep.chunk_pad)
    theta_r = ml.theta_r_vector(config)
    Jp, thp = jax.jit(ml.prefix_window_costs, static_argnums=(3, 4))(
        basis, data, cw, config.prefix_block, prep.l_max, config.lambda_r, theta_r)
    w = ml.chunk_windows_to_absolute(chunks, cw)
    Jd, thd = jax.jit(ml.direct_window_costs, static_argnums=(3, 6))(
        basis, prep.arrays, w, prep.l_max, config.lambda_r, theta_r, 16)
    return np.asarray(Jp), np.asarray(Jd), np.asarray(thp), np.asarray(thd), prep, w


def test_direct_and_prefix_costs_agree(small_log):
    log, _ = small_log
    config = small_config()
    prep = ml.prepare(config, log)
    basis = ml.init_basis(config, prep, jax.random.key(0))
    Jp, Jd, thp, thd, prep, w = _costs_both_ways(basis, log, config, jax.random.key(1))
    np.testing.assert_allclose(Jp, Jd, rtol=1e-4)
    np.testing.assert_allclose(Jp.mean(), Jd.mean(), rtol=1e-5)
    np.testing.assert_allclose(thp, thd, rtol=1e-3, atol=1e-4)
    assert len(set(np.asarray(w.length).tolist())) > 10 and (Jd > 0).all()
    # and the cost really is sum ||y - H theta*||^2 of each window, computed here from scratch
    H_all = np.asarray(jax.jit(jax.vmap(ml.regressors, in_axes=(None, 0, 0, 0)))(basis, log.x, log.u, log.E))
    for i in range(5):
        t, s, L = int(w.traj[i]), int(w.start[i]), int(w.length[i])
        H, y = H_all[t, s:s + L].astype(np.float64), np.asarray(log.y[t, s:s + L], np.float64)
        theta = augmented_lstsq(H, y, config.lambda_r, np.ones(4))
        np.testing.assert_allclose(thd[i], theta, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(Jd[i], np.sum((y - np.einsum("tnk,k->tn", H, theta)) ** 2), rtol=1e-4)


def test_direct_microbatching_changes_nothing(small_log):
    log, _ = small_log
    config = small_config()
    prep = ml.prepare(config, log)
    basis = ml.init_basis(config, prep, jax.random.key(0))
    w = ml.sample_windows(jax.random.key(2), prep.train_offset, prep.train_length, 37, prep.l_min, prep.l_max)
    f = jax.jit(ml.direct_window_costs, static_argnums=(3, 6))
    whole, _ = f(basis, prep.arrays, w, prep.l_max, 0.1, jnp.ones(4), None)
    micro, _ = f(basis, prep.arrays, w, prep.l_max, 0.1, jnp.ones(4), 8)   # 5 micro-batches, last one padded
    np.testing.assert_allclose(micro, whole, rtol=1e-5)


def test_prefix_and_direct_gradients_agree(small_log):
    log, _ = small_log
    config = small_config()
    prep = ml.prepare(config, log)
    basis = ml.init_basis(config, prep, jax.random.key(0))
    chunks = ml.sample_chunks(jax.random.key(5), prep.train_offset, prep.train_length, 2, prep.chunk_len)
    cw = ml.sample_windows_in_chunks(jax.random.key(6), chunks.length, 24, prep.l_min, prep.l_max)
    data = ml.gather(prep.arrays, chunks.traj, chunks.start, prep.chunk_pad)
    w = ml.chunk_windows_to_absolute(chunks, cw)

    def prefix(params):
        return ml.prefix_window_costs(basis.replace(params=params), data, cw, 32, prep.l_max, 0.1, jnp.ones(4))[0].mean()

    def direct(params):
        return ml.direct_window_costs(basis.replace(params=params), prep.arrays, w, prep.l_max, 0.1, jnp.ones(4))[0].mean()

    gp = jax.jit(jax.grad(prefix))(basis.params)
    gd = jax.jit(jax.grad(direct))(basis.params)
    for a, b in zip(jax.tree.leaves(gp), jax.tree.leaves(gd)):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow
def test_prefix_agreement_at_realistic_length():
    """150 000-step trajectory (the simulation study's), the chunk = the whole 135 000-step training segment,
    and the true basis (near-perfect fit, y'y >> J): the two-level, block-centred prefix sums agree with the
    direct sums, where a plain float32 cumulative sum over the trajectory does not."""
    log, _, truth = dataset.synthetic_log(jax.random.key(0), num_trajectories=1, num_steps=150_000, feature_dim=4,
                                          noise_std=0.01, hidden=8)
    config = ml.TrainConfig(chunk_s=None)
    Jp, Jd, thp, thd, prep, w = _costs_both_ways(truth["basis"], log, config, jax.random.key(1), K=96, n_chunks=1)
    assert prep.chunk_len == 135_000
    np.testing.assert_allclose(Jp.mean(), Jd.mean(), rtol=1e-4)
    scale = Jd.mean()
    assert np.all(np.abs(Jp - Jd) <= 1e-4 * Jd + 1e-4 * scale), np.max(np.abs(Jp - Jd) / Jd)
    assert np.median(np.abs(Jp - Jd) / Jd) < 1e-5

    # naive single-level prefix sums of the uncentred statistics over the whole chunk
    data = ml.gather(prep.arrays, jnp.zeros(1, jnp.int32), jnp.zeros(1, jnp.int32), prep.chunk_pad)
    flat = ml.LogArrays(*(a[0] for a in data))
    H = ml.regressors(truth["basis"], flat.x, flat.u, flat.E)
    S = ml.step_statistics(H, flat.y)
    P = jnp.concatenate([jnp.zeros((1, S.shape[1])), jnp.cumsum(S, axis=0)])
    sums = P[w.start + w.length] - P[w.start]
    HtH, Hty, yty = sums[:, :16].reshape(-1, 4, 4), sums[:, 16:20], sums[:, -1]
    naive = ml.window_cost_from_statistics(HtH, Hty, yty, ml.ridge_theta(HtH, Hty, 0.1, jnp.ones(4)))
    assert np.max(np.abs(np.asarray(naive) - Jd) / Jd) > 1e-2  # the failure the two-level scheme avoids


# ----------------------------------------------------------------------------------------------------
# Sampling


def test_window_sampling_follows_algorithm_1():
    offset, length = jnp.array([0, 0, 0]), jnp.array([1000, 400, 700])
    w = jax.jit(ml.sample_windows, static_argnums=(3, 4, 5))(jax.random.key(0), offset, length, 20000, 24, 300)
    traj, start, L = (np.asarray(a) for a in w)
    assert L.min() == 24 and L.max() == 300
    assert abs(L.mean() - 162) < 3                                     # U{24..300}
    assert (start >= 0).all() and (start + L <= np.asarray(length)[traj]).all()
    assert np.allclose(np.bincount(traj) / len(traj), 1 / 3, atol=0.02)  # n ~ U{trajectories}
    assert start[traj == 0].max() > 650 and start.min() == 0           # starts span the whole segment
    # validation segments: offsets respected
    w2 = ml.sample_windows(jax.random.key(1), jnp.array([900]), jnp.array([100]), 500, 10, 50)
    assert (np.asarray(w2.start) >= 900).all() and (np.asarray(w2.start + w2.length) <= 1000).all()


def test_chunk_sampling_keeps_windows_inside_chunks():
    chunks = ml.sample_chunks(jax.random.key(0), jnp.array([0, 0]), jnp.array([5000, 800]), 64, 1200)
    assert (np.asarray(chunks.length) == np.where(np.asarray(chunks.traj) == 1, 800, 1200)).all()
    cw = ml.sample_windows_in_chunks(jax.random.key(1), chunks.length, 640, 24, 600)
    assert (np.asarray(cw.start) >= 0).all()
    assert (np.asarray(cw.start + cw.length) <= np.asarray(chunks.length)[np.asarray(cw.chunk)]).all()
    w = ml.chunk_windows_to_absolute(chunks, cw)
    assert (np.asarray(w.start + w.length) <= np.array([5000, 800])[np.asarray(w.traj)]).all()


# ----------------------------------------------------------------------------------------------------
# Training step, spectral normalisation, input validation


def test_spectral_norms_within_bound_after_every_step(small_log):
    log, _ = small_log
    config = small_config(learning_rate=0.05, spectral_bound=0.8)
    prep = ml.prepare(config, log)
    k_init, k_train = jax.random.split(jax.random.key(0))
    basis = ml.init_basis(config, prep, k_init)
    opt = ml.make_optimizer(config)
    state = ml.TrainState(basis.params, opt.init(basis.params), jnp.zeros((), jnp.int32))
    run = ml.make_train_steps(config, prep, basis, opt, k_train)
    at_bound = 0
    for _ in range(6):
        new, metrics = run(state, prep.arrays, prep.train_offset, prep.train_length, n_steps=1)
        assert np.isfinite(metrics["loss"]).all()
        assert not np.allclose(new.params["dense_0"]["kernel"], state.params["dense_0"]["kernel"])
        for name, sigma in networks.spectral_norms(new.params).items():
            exact = np.linalg.norm(np.asarray(new.params[name]["kernel"], np.float64), 2)
            assert exact <= 0.8 + 1e-5, (name, exact)
            at_bound += abs(exact - 0.8) < 1e-4
        state = new
    assert at_bound > 0  # the projection was active (lr 0.05 pushes kernels past the bound)


def test_training_lowers_loss(small_log):
    """A short run through ``train`` (determinism and resume are tested in test_checkpoint.py)."""
    log, _ = small_log
    config = small_config(steps=30)
    seen = []
    a = ml.train(config, log, progress_fn=lambda step, m: seen.append((step, sorted(m))))
    assert [s for s, _ in seen] == [0, 10, 20, 30]
    assert {"loss", "val_loss", "windows_per_s", "rmse", "grad_norm"} <= set(seen[-1][1])
    val = [h["val_loss"] for h in a.history if "val_loss" in h]
    assert val[-1] < val[0]
    assert [h["step"] for h in a.history] == [0, 10, 20, 30]
    assert a.theta_converged.shape == (4,) and np.isfinite(a.theta_converged).all()
    assert isinstance(a.basis, networks.MLPBasis) and a.basis(jnp.zeros(2), jnp.zeros(5)).shape == (2, 2, 4)


def test_bad_inputs_raise_before_tracing(small_log):
    log, _ = small_log
    with pytest.raises(ValueError, match="window_max_s"):
        ml.prepare(small_config(window_max_s=20.0, chunk_s=40.0), log)   # 400 steps > 150-step held-out segment
    with pytest.raises(ValueError, match="window_min_s"):
        ml.validate_config(small_config(window_min_s=7.0))
    with pytest.raises(ValueError, match="formulation"):
        ml.validate_config(small_config(formulation="fast"))
    with pytest.raises(ValueError, match="chunk_s"):
        ml.validate_config(small_config(chunk_s=3.0))
    with pytest.raises(ValueError, match="batch_windows"):
        ml.validate_config(small_config(batch_windows=0))
    with pytest.raises(ValueError, match="lambda_r"):
        ml.validate_config(small_config(lambda_r=0.0))
    with pytest.raises(ValueError, match="theta_r"):
        ml.validate_config(small_config(theta_r=(1.0, 1.0)))
    bad = log.replace(y=np.asarray(log.y).copy())
    bad.y[1, 7, 0] = np.nan
    with pytest.raises(ValueError, match=r"y contains NaN.*trajectory 1, step 7"):
        ml.train(small_config(), bad)
    with pytest.raises(ValueError, match="u has shape"):
        ml.prepare(small_config(), log.replace(u=np.asarray(log.u)[:, :10]))


# ----------------------------------------------------------------------------------------------------
# End to end on logs with a known basis


@pytest.mark.slow
def test_training_recovers_known_basis():
    """Logs y = Phi_true(x, E) theta u + noise with theta piecewise constant per trajectory: the held-out
    window cost falls >= 10x, and the learned Phi theta* reproduces Phi_true theta on held-out windows."""
    log, _, truth = dataset.synthetic_log(jax.random.key(7), num_trajectories=4, num_steps=4000, feature_dim=4,
                                          noise_std=0.01, theta_hold_s=60.0)
    # 400 steps (measured: the held-out cost falls 51x and the relative error is 0.074; at 600 steps 58x and 0.067;
    # at 250 steps 0.114, which fails)
    config = ml.TrainConfig(steps=400, hidden=(64, 64), window_max_s=10.0, chunk_s=20.0, chunks_per_step=8,
                            batch_windows=64, val_windows=256, log_every=50, eval_every=100,
                            checkpoint_every=400, learning_rate=5e-3)
    result = ml.train(config, log)
    val = [h["val_loss"] for h in result.history if "val_loss" in h]
    assert val[-1] < val[0] / 10, val

    prep = ml.prepare(config, log)
    w = ml.sample_windows(jax.random.key(99), prep.val_offset, prep.val_length, 128, prep.l_min, prep.l_max)
    _, theta = jax.jit(ml.direct_window_costs, static_argnums=(3,))(
        result.basis, prep.arrays, w, prep.l_max, 0.1, jnp.ones(4))
    H_all = np.asarray(jax.jit(jax.vmap(ml.regressors, in_axes=(None, 0, 0, 0)))(result.basis, log.x, log.u, log.E))
    err = sq = 0.0
    for i in range(128):
        t, s, L = int(w.traj[i]), int(w.start[i]), int(w.length[i])
        pred = np.einsum("tnk,k->tn", H_all[t, s:s + L], np.asarray(theta[i]))
        err += np.sum((pred - truth["clean"][t, s:s + L]) ** 2)
        sq += np.sum(truth["clean"][t, s:s + L] ** 2)
    assert np.sqrt(err / sq) < 0.1, np.sqrt(err / sq)


def test_numpy_reference_of_the_benchmark_matches_jax(small_log):
    """experiments/bench_training's NumPy loss and hand-written gradient equal JAX's on the same windows,
    so the benchmark compares implementations of the same computation."""
    from experiments.bench_training import check_numpy_against_jax

    log, _ = small_log
    config = small_config()
    prep = ml.prepare(config, log)
    log_np = {k: np.asarray(getattr(log, k)) for k in ("x", "u", "E", "y")}
    diffs = check_numpy_against_jax(config, prep, log_np, K=6)
    assert diffs["loss_rel_diff"] < 1e-5 and diffs["grad_max_rel_diff"] < 1e-4, diffs


def test_other_dimensions_n3_m1():
    """Nothing assumes n = m = 2: a log with n = 3, m = 1 and n_theta = 2 trains, and both formulations agree."""
    log, _, _ = dataset.synthetic_log(jax.random.key(4), num_trajectories=1, num_steps=1500, feature_dim=2,
                                      n=3, m=1, n_theta=2)
    config = small_config(n_theta=2, theta_r=(1.0, 0.5), steps=10, log_every=10, eval_every=10,
                          checkpoint_every=10)
    result = ml.train(config, log)
    assert result.basis(jnp.zeros(3), jnp.zeros(2)).shape == (3, 1, 2) and result.theta_converged.shape == (2,)
    Jp, Jd, *_ = _costs_both_ways(result.basis, log, config, jax.random.key(2), K=16, n_chunks=2)
    np.testing.assert_allclose(Jp, Jd, rtol=1e-4)
