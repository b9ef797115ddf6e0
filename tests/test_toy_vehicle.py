"""A second vehicle defined only here runs through the library unchanged: the proof that the law interface
generalises. A 1-D cart (n = m = 1) with a speed-dependent nominal A_n(v) = -(a0 + a1 v^2) and a control gain
that depends on the terrain under it drives through `magic_jax.rollout`, `magic_jax.adaptation`,
`magic_jax.dataset.collect` and `magic_jax.meta_learning` with no change to library code."""
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax import dataset, meta_learning as ml
from magic_jax.basis import constant_phi
from magic_jax.control import make_composite_controller
from magic_jax.interfaces import Obs, VehicleLaw
from magic_jax.laws import regularised_solve
from magic_jax.reference import RefSample
from magic_jax.rollout import run_monte_carlo, trajectory_metrics


@struct.dataclass
class CartParams:
    a0: jnp.ndarray = 0.5          # nominal and true drag: v_dot = -(a0 + a1 v^2) v + b(terrain) u
    a1: jnp.ndarray = 0.3
    b: jnp.ndarray = struct.field(default_factory=lambda: jnp.array([1.5, 1.5]))  # true gain per terrain
    stripe_m: jnp.ndarray = 5.0    # terrain alternates every stripe_m metres


@struct.dataclass
class CartState:
    p: jnp.ndarray
    v: jnp.ndarray


class CartWorld:
    dt, m, feature_dim = 0.05, 1, 2

    def reset(self, params, key):
        return CartState(p=jax.random.uniform(key, (), minval=-1.0, maxval=1.0), v=jnp.zeros(()))

    def terrain(self, params, p):
        return (jnp.floor(p / params.stripe_m) % 2).astype(jnp.int32)

    def step(self, params, state, u):
        b = params.b[self.terrain(params, state.p)]
        h = self.dt / 4

        def f(z):
            p, v = z
            return jnp.stack([v, -(params.a0 + params.a1 * v**2) * v + b * u[0]])

        z = jnp.stack([state.p, state.v])
        for _ in range(4):
            k1 = f(z)
            k2 = f(z + 0.5 * h * k1)
            k3 = f(z + 0.5 * h * k2)
            k4 = f(z + h * k3)
            z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return CartState(p=z[0], v=z[1])

    def observe(self, params, state):
        t = self.terrain(params, state.p)
        v = state.v[None]
        return Obs(pose=jnp.stack([state.p, 0.0, 0.0]), v=v, x=v, features=jax.nn.one_hot(t, 2), terrain=t)


@struct.dataclass
class CartLaw(VehicleLaw):
    """s = v - v_ref, u = -b_hat^-1 (k s + A_n(v) v - v_ref_dot), so s_dot = -k s when b_hat is exact."""

    a0: jnp.ndarray
    a1: jnp.ndarray
    b_n: jnp.ndarray
    k: jnp.ndarray

    def nominal_shapes(self):
        return (1, 1), (1, 1)

    def nominal(self, obs):
        return jnp.reshape(-(self.a0 + self.a1 * obs.x[0] ** 2), (1, 1)), jnp.reshape(self.b_n, (1, 1))

    def control(self, obs, ref, B_hat):
        A_n, _ = self.nominal(obs)
        s = obs.x - ref.v
        u, singular = regularised_solve(B_hat, self.k * s + A_n @ obs.x - ref.v_dot, 1e-3)
        return -u, s, singular


@struct.dataclass
class SineSpeed:
    """v_ref(t) = c + a sin(w t + phase): a persistently exciting speed reference."""

    c: jnp.ndarray
    a: jnp.ndarray
    w: jnp.ndarray
    phase: jnp.ndarray

    def init(self, pose):
        return jnp.zeros(())

    def step(self, state, k, pose, dt):
        t = k * dt
        v = self.c + self.a * jnp.sin(self.w * t + self.phase)
        v_dot = self.a * self.w * jnp.cos(self.w * t + self.phase)
        z2 = jnp.zeros(2)
        return RefSample(v=v[None], v_dot=v_dot[None], p_d=z2, v_d=z2, a_d=z2, psi_d=jnp.zeros(()),
                         omega_d=jnp.zeros(())), state


def make_reference(key):
    k1, k2 = jax.random.split(key)
    return SineSpeed(c=jnp.float32(1.0), a=jax.random.uniform(k1, (), minval=0.3, maxval=0.8),
                     w=jnp.float32(0.8), phase=jax.random.uniform(k2, (), maxval=2 * jnp.pi))


LAW = CartLaw(a0=jnp.float32(0.5), a1=jnp.float32(0.3), b_n=jnp.float32(1.0), k=jnp.float32(1.0))


def _controller(basis, theta0=None, adapt=True, **kw):
    return make_composite_controller(LAW, CartWorld.dt, basis, gamma0=1.0, Q=0.01, R=0.1, lam=0.0, theta0=theta0,
                                     adapt=adapt, **kw)


def test_toy_cart_theta_converges_to_the_true_gain_error():
    """Constant Phi (n_theta = 1): theta = b - b_n = 0.5 is in the span, so theta_hat converges to it."""
    world, wp = CartWorld(), CartParams()
    keys = jax.random.split(jax.random.key(0), 4)
    traj = run_monte_carlo(world, wp, _controller(constant_phi(1, 1)), make_reference, keys, 1200)
    theta = np.asarray(traj.theta)[:, :, 0]
    assert theta.shape == (4, 1200)
    np.testing.assert_allclose(theta[:, -200:].mean(axis=1), 0.5, atol=0.02)
    assert (theta[:, 0] == 0).all()                   # it started at 0 and moved there
    pd = run_monte_carlo(world, wp, _controller(constant_phi(1, 1), adapt=False), make_reference, keys, 1200)
    err = trajectory_metrics(traj, world.dt)["cumulative_error"]
    err_pd = trajectory_metrics(pd, world.dt)["cumulative_error"]
    assert (np.asarray(err) < np.asarray(err_pd)).all()   # adaptation beats the fixed nominal model


def test_toy_cart_logs_train_a_basis_that_runs_in_the_loop():
    """collect -> meta-learning -> closed loop, on terrains with different true gains (b = 1.5 and 0.6)."""
    world, wp = CartWorld(), CartParams(b=jnp.array([1.5, 0.6]))
    log, meta = dataset.collect(world, wp, jax.random.key(1), num_trajectories=2, num_steps=2400, model=LAW,
                                u_low=-1.0, u_high=1.5, hold_s=(0.5, 2.0))
    assert log.x.shape == (2, 2400, 1) and log.u.shape == (2, 2400, 1) and log.y.shape == (2, 2400, 1)
    # the residual of each interval is (b - b_n) u up to the O(dt) error of the finite difference
    terrain = np.argmax(np.asarray(log.E), axis=-1)
    gain_error = np.where(terrain == 0, 0.5, -0.4)[..., None] * np.asarray(log.u)
    assert np.corrcoef(gain_error.ravel(), np.asarray(log.y).ravel())[0, 1] > 0.95
    config = ml.TrainConfig(steps=60, n_theta=2, theta_r=1.0, hidden=(32, 32), window_min_s=1.2, window_max_s=6.0,
                            chunk_s=12.0, chunks_per_step=4, batch_windows=32, val_windows=64, log_every=20,
                            eval_every=20, checkpoint_every=60, learning_rate=3e-3)
    result = ml.train(config, log)
    val = [h["val_loss"] for h in result.history if "val_loss" in h]
    assert val[-1] < val[0]
    assert result.basis.shape == (1, 1, 2)
    keys = jax.random.split(jax.random.key(2), 3)
    cp = _controller(result.basis, theta0=jnp.asarray(result.theta_converged))
    traj = run_monte_carlo(world, wp, cp, make_reference, keys, 600)
    assert np.isfinite(np.asarray(traj.theta)).all() and np.asarray(traj.phi).shape == (3, 600, 1, 1, 2)
