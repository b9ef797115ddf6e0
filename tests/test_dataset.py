"""Driving logs: the collector (any World), residuals as on hardware, validation, .npz round trip."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs.base import Obs
from envs.terrain import uniform_terrain
from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax import dataset
from magic_jax.vehicle import nominal_matrices


@struct.dataclass
class _State:
    v: jnp.ndarray


class LinearWorld:
    """A duck-typed World with n = 3, m = 1: v_dot = A v + b_true u, features = [u-independent ramp]."""

    dt, n, m, feature_dim = 0.1, 3, 1, 2

    def __init__(self):
        self.A = -jnp.diag(jnp.array([1.0, 2.0, 0.5]))
        self.b_true = jnp.array([[1.0], [0.5], [-1.0]])

    def default_params(self):
        return None

    def reset(self, params, key):
        return _State(v=jnp.zeros(3))

    def step(self, params, state, u):
        # exact discretisation of v_dot = A v + b u with u held (A diagonal)
        a = jnp.diag(self.A)
        e = jnp.exp(a * self.dt)
        return _State(v=e * state.v + (e - 1.0) / a * (self.b_true @ u))

    def observe(self, params, state):
        return Obs(pose=jnp.zeros(3), v=state.v, x=state.v, features=jnp.array([1.0, -1.0]), terrain=jnp.array(-1))


def test_collector_on_analytic_world_gives_hardware_residual():
    """Uniform terrain with eta: y = LPF(v_dot) - (A v + B_n u) must equal (eta - 1) B_n u up to the
    O(dt^2) error of the trapezoidal finite difference."""
    world = TrackedAnalyticWorld(dt=0.05)
    params = world.default_params(terrain=uniform_terrain(eta=0.6))
    A, B = nominal_matrices(params.vehicle)
    log, how = dataset.collect(world, params, jax.random.key(0), num_trajectories=2, num_steps=400, A=A, B=B,
                               u_low=[0.0, -1.0], u_high=[1.0, 1.0], hold_s=(0.5, 2.0))
    assert log.x.shape == (2, 400, 2) and log.u.shape == (2, 400, 2) and log.y.shape == (2, 400, 2)
    assert log.E.shape == (2, 400, 1) and log.dt == 0.05 and how["world"] == "TrackedAnalyticWorld"
    expected = np.einsum("nm,ktm->ktn", -0.4 * np.asarray(B), log.u)
    np.testing.assert_allclose(log.y, expected, atol=0.02 * np.abs(expected).max())
    assert not np.allclose(log.x[0], log.x[1])  # different trajectories
    # piecewise-constant inputs held between 10 and 40 steps (the last run may be cut by the log's end)
    changes = np.flatnonzero(np.any(np.diff(log.u[0], axis=0) != 0, axis=1)) + 1
    runs = np.diff(np.concatenate([[0], changes]))
    assert runs.min() >= 10 and runs.max() <= 40 and len(runs) >= 9
    assert (log.u[..., 0] >= 0).all() and (log.u[..., 0] <= 1).all()


def test_collector_uses_only_the_world_protocol_and_any_dimensions():
    world = LinearWorld()
    log, _ = dataset.collect(world, None, jax.random.key(1), num_trajectories=1, num_steps=300, A=world.A,
                             B=jnp.zeros((3, 1)), u_low=-1.0, u_high=1.0, hold_s=(0.5, 1.0))
    assert log.x.shape == (1, 300, 3) and log.u.shape == (1, 300, 1) and log.E.shape == (1, 300, 2)
    # with B_n = 0 the residual is the whole input effect, b_true u (exact discretisation, trapezoid FD)
    np.testing.assert_allclose(log.y[0], log.u[0] @ np.asarray(world.b_true).T, rtol=0, atol=0.01)
    with pytest.raises(ValueError, match=r"B must have shape \(n, m\) = \(3, 1\)"):
        dataset.collect(world, None, jax.random.key(1), num_trajectories=1, num_steps=10, A=world.A,
                        B=jnp.zeros((3, 2)), u_low=-1.0, u_high=1.0)
    with pytest.raises(ValueError, match="u_low"):
        dataset.collect(world, None, jax.random.key(1), num_trajectories=1, num_steps=10, A=world.A,
                        B=jnp.zeros((3, 1)), u_low=1.0, u_high=1.0)


def _tiny_log(N=2, T=50, seed=0):
    rng = np.random.default_rng(seed)
    return dataset.DrivingLog(x=rng.normal(size=(N, T, 2)).astype(np.float32),
                              u=rng.normal(size=(N, T, 3)).astype(np.float32),
                              E=rng.normal(size=(N, T, 4)).astype(np.float32),
                              y=rng.normal(size=(N, T, 2)).astype(np.float32),
                              lengths=np.array([T, T - 7][:N], np.int32), dt=0.05)


def test_save_load_round_trip_is_exact(tmp_path):
    log = _tiny_log()
    path = tmp_path / "sub" / "log.npz"
    meta = dataset.save_log(path, log, {"kind": "test", "seed": 3})
    back, meta2 = dataset.load_log(path)
    for name in ("x", "u", "E", "y", "lengths"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
    assert back.dt == 0.05 and meta2 == meta
    assert meta2["feature_dim"] == 4 and meta2["made_by"] == {"kind": "test", "seed": 3}
    assert meta2["sha256"] == dataset.log_hash(log) == dataset.log_hash(back)
    assert [p for p in os.listdir(tmp_path / "sub") if p.startswith(".tmp")] == []
    changed = log.replace(y=log.y + np.float32(1e-3))
    assert dataset.log_hash(changed) != dataset.log_hash(log)


def test_load_rejects_missing_corrupt_and_tampered_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        dataset.load_log(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable log"):
        dataset.load_log(bad)
    log = _tiny_log()
    path = tmp_path / "log.npz"
    dataset.save_log(path, log)
    with np.load(path) as z:
        entries = {k: z[k] for k in z.files}
    entries["y"] = entries["y"] * 2
    np.savez(tmp_path / "tampered.npz", **entries)
    with pytest.raises(ValueError, match="hash"):
        dataset.load_log(tmp_path / "tampered.npz")
    del entries["E"]
    np.savez(tmp_path / "partial.npz", **entries)
    with pytest.raises(ValueError, match="lacks entries"):
        dataset.load_log(tmp_path / "partial.npz")


def test_validate_log_names_the_field():
    log = _tiny_log()
    dataset.validate_log(log)
    with pytest.raises(ValueError, match="E has shape"):
        dataset.validate_log(log.replace(E=log.E[:, :10]))
    with pytest.raises(ValueError, match=r"x must have shape \(N, T, dim\)"):
        dataset.validate_log(log.replace(x=log.x[0]))
    with pytest.raises(ValueError, match="lengths must lie"):
        dataset.validate_log(log.replace(lengths=np.array([51, 3], np.int32)))
    with pytest.raises(ValueError, match="dt"):
        dataset.validate_log(log.replace(dt=0.0))
    E = log.E.copy()
    E[0, 3, 1] = np.inf
    with pytest.raises(ValueError, match=r"E contains NaN or inf .*trajectory 0, step 3"):
        dataset.validate_log(log.replace(E=E))


def test_stack_trajectories_pads_and_records_lengths():
    rng = np.random.default_rng(0)
    trs = [{k: rng.normal(size=(T, d)) for k, d in (("x", 2), ("u", 2), ("E", 3), ("y", 2))} for T in (30, 45)]
    log = dataset.stack_trajectories(trs, dt=0.1)
    assert log.x.shape == (2, 45, 2) and log.lengths.tolist() == [30, 45]
    assert (log.y[0, 30:] == 0).all()
    np.testing.assert_allclose(log.E[1], trs[1]["E"], rtol=1e-6)


def test_synthetic_log_residual_is_phi_theta_u():
    log, meta, truth = dataset.synthetic_log(jax.random.key(0), num_trajectories=2, num_steps=300, feature_dim=3,
                                             noise_std=0.0, theta_hold_s=5.0)
    phi = jax.vmap(jax.vmap(truth["basis"]))(jnp.asarray(log.x), jnp.asarray(log.E))
    d = np.einsum("ntamk,ntk,ntm->nta", phi, truth["theta"], log.u)
    np.testing.assert_allclose(log.y, d, rtol=1e-4, atol=1e-5)
    assert len(np.unique(truth["theta"][0], axis=0)) == 300 // 100  # theta redrawn every 5 s


def _closed_loop_with_filter_state(eta, lpf_alpha, n_steps, key):
    """A closed loop of the tracked controller (constant Phi, filter on) as a Drive, plus what the controller
    regressed on at each step: its filtered residual y_f and filtered regressor H_f."""
    from magic_jax.control import control, init_controller
    from tests.helpers import velocity_reference_fn, world_and_controller

    world, wp, cp = world_and_controller(eta=eta, lpf_alpha=lpf_alpha)
    reference = velocity_reference_fn(n_steps, world.dt, v_range=(-1.0, 1.0), omega_range=(-1.0, 1.0))(key)
    ws = world.reset(wp, key)

    def step(carry, k):
        ws, cs, rs = carry
        obs = world.observe(wp, ws)
        ref, rs = reference.step(rs, k, obs.pose, world.dt)
        u, cs, info = control(cp, cs, obs, ref)
        A_n, B_n = cp.law.nominal(obs)
        out = (obs.x, obs.v, obs.pose, info.u, obs.features, A_n, B_n, cs.y_filt, cs.H_filt)
        return (world.step(wp, ws, u), cs, rs), out

    @jax.jit
    def run():
        (ws_end, _, _), out = jax.lax.scan(step, (ws, init_controller(cp), reference.init(ws.q)), jnp.arange(n_steps))
        last = world.observe(wp, ws_end)
        x, v, pose, u, E, A, B, y_f, H_f = out
        d = dataset.Drive(x=jnp.concatenate([x, last.x[None]]), v=jnp.concatenate([v, last.v[None]]), pose=pose,
                          u=u, E=E, A=A, B=B)
        return d, y_f, H_f

    d, y_f, H_f = run()
    return cp, d, np.asarray(y_f), np.asarray(H_f)


def test_logged_residual_and_regressor_are_what_the_filtered_controller_regresses_on():
    """With the controller's low-pass filter on (alpha = 0.3, tau = 0.12 s), the log of the same drive holds the
    unfiltered (y, H) pairs (H as training builds it, Phi(x, E) u) and the controller's (y_f, H_f) are both of
    them through one filter; y = H theta* and y_f = H_f theta* hold alike for the true theta* of eta B_n, while a
    log that filtered y only (the former collector) would pair F[y] with H, which theta* misses far worse (measured:
    RMS misfit 5e-4 for both consistent pairs, 0.058 for F[y] against H, y's RMS being 0.87)."""
    from magic_jax import meta_learning as ml
    from magic_jax.residual import low_pass

    eta, alpha, T = 0.6, 0.3, 300
    cp, d, y_f, H_f = _closed_loop_with_filter_state(eta, alpha, T, jax.random.key(4))
    A, B = np.asarray(cp.law.A), np.asarray(cp.law.B)
    log = dataset.log_from_drives(jax.tree.map(lambda a: a[None], d), 0.05, 0.0, constant=(A, B))
    y = np.asarray(log.y[0])                                                           # (T, n): interval t
    H = np.asarray(ml.regressors(cp.basis, jnp.asarray(log.x[0]), jnp.asarray(log.u[0]), jnp.asarray(log.E[0])))

    def lpf(a):
        return np.asarray(jax.lax.scan(lambda c, r: (low_pass(c, r, alpha),) * 2, a[0], a)[1])

    # The controller at step t + 1 regresses on the filter of the log's intervals 0..t.
    np.testing.assert_allclose(y_f[1:], lpf(y)[:-1], rtol=0, atol=1e-5 * np.abs(y).max())
    np.testing.assert_allclose(H_f[1:], lpf(H)[:-1], rtol=0, atol=1e-6 * np.abs(H).max())
    assert np.abs(y_f[0]).max() == 0 and np.abs(H_f[0]).max() == 0  # no measured interval at step 0

    theta_true = ((eta - 1.0) * B).reshape(-1)  # constant Phi: Phi theta = theta reshaped to (n, m)
    miss = lambda y_, H_: np.sqrt(np.mean((y_ - H_ @ theta_true) ** 2))  # noqa: E731
    scale = np.sqrt(np.mean(y ** 2))
    log_miss, ctrl_miss, filtered_y_only = miss(y, H), miss(y_f[1:], H_f[1:]), miss(lpf(y), H)
    assert log_miss < 0.005 * scale and ctrl_miss < 0.005 * scale, (log_miss, ctrl_miss, scale)
    assert filtered_y_only > 30 * max(log_miss, ctrl_miss), (filtered_y_only, log_miss, ctrl_miss)


def test_collector_refuses_a_filtered_log():
    world = TrackedAnalyticWorld(dt=0.05)
    params = world.default_params(terrain=uniform_terrain(eta=0.6))
    A, B = nominal_matrices(params.vehicle)
    for tau in (0.2, -0.1, float("nan")):
        with pytest.raises(ValueError, match="lpf_tau must be 0"):
            dataset.collect(world, params, jax.random.key(0), num_trajectories=1, num_steps=20, A=A, B=B,
                            u_low=[0.0, -1.0], u_high=[1.0, 1.0], lpf_tau=tau)
    cp, d, _, _ = _closed_loop_with_filter_state(0.6, 0.3, 20, jax.random.key(0))
    with pytest.raises(ValueError, match="lpf_tau must be 0"):
        dataset.log_from_drives(jax.tree.map(lambda a: a[None], d), 0.05, 0.2, constant=(A, B))
