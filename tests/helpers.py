"""Shared set-ups for the controller tests: the paper's simulation gains on the analytic tracked world."""
import jax.numpy as jnp

from envs.tracked_analytic import TrackedAnalyticWorld, uniform_terrain
from magic_jax.basis import constant_phi
from magic_jax.control import make_controller
from magic_jax.reference import random_velocity_reference
from magic_jax.vehicle import nominal_matrices

# tab:control_coeffs_sim
SIM_GAINS = dict(k_d=[0.05, 0.1], gamma0=0.01, R=0.1, Q=1.0, lam=0.01)


def world_and_controller(eta=1.0, dt=0.05, substeps=2, integrator="rk4", **overrides):
    world = TrackedAnalyticWorld(dt=dt, integrator=integrator, substeps=substeps)
    wp = world.default_params(terrain=uniform_terrain(eta=eta))
    A, B = nominal_matrices(wp.vehicle)
    kw = dict(SIM_GAINS)
    kw.update(overrides)
    cp = make_controller(A, B, dt, constant_phi(), **kw)
    return world, wp, cp


def velocity_reference_fn(n_steps, dt, **kw):
    def make(key):
        return random_velocity_reference(key, n_steps, dt, **kw)
    return make


def obs_of(v, features=None):
    """An Obs for the tracked law: x = v, no pose or terrain."""
    from magic_jax.interfaces import Obs

    v = jnp.asarray(v, jnp.float32)
    return Obs(pose=jnp.zeros(3), v=v, x=v, features=jnp.zeros(1) if features is None else jnp.asarray(features),
               terrain=jnp.asarray(-1))


def ref_of(v_ref, v_ref_dot=None):
    """A RefSample carrying only a velocity reference (the rest zero)."""
    from magic_jax.reference import RefSample

    v_ref = jnp.asarray(v_ref, jnp.float32)
    z2 = jnp.zeros(2)
    return RefSample(v=v_ref, v_dot=z2 if v_ref_dot is None else jnp.asarray(v_ref_dot, jnp.float32), p_d=z2,
                     v_d=z2, a_d=z2, psi_d=jnp.zeros(()), omega_d=jnp.zeros(()))
