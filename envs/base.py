"""The small interface every simulated world implements (analytic and MJX alike).

A world is a stateless object whose methods are pure functions of explicit pytrees (gymnax style):

    params = world.default_params()
    state  = world.reset(params, key)
    obs    = world.observe(params, state)          # Obs(pose, v, x, features, terrain)
    state  = world.step(params, state, u)          # one control period (world.dt seconds)

Everything a sweep may vary is a leaf of ``params`` so ``jax.vmap`` can batch it.
"""
from __future__ import annotations

import copy
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from magic_jax.interfaces import Obs  # noqa: F401 (re-exported: the observation every world returns)


class World(Protocol):
    """Structural type of a world; see the module docstring."""

    dt: float           # control period [s]
    m: int              # dimension of the world's input u
    feature_dim: int    # p
    # Optional: True where ``step`` may run through `magic_jax.small_ops` under MAGIC_JAX_SMALL_OPS=1 (its small
    # products elementwise, its substep loop unrolled); worlds without it (MJX) step as written.
    elementwise_step: bool = False

    # The adaptive subsystem's sizes (n, m of x_dot = A_n x + B_n u + (Phi theta) u) belong to the vehicle's
    # control law (magic_jax.interfaces.VehicleLaw), not to the world: the car's world takes (u_v, delta) while
    # its lateral law adapts on x = (v_y, omega) with u = delta.

    def default_params(self) -> Any: ...

    def reset(self, params: Any, key: jax.Array) -> Any: ...

    def step(self, params: Any, state: Any, u: jnp.ndarray) -> Any: ...

    def observe(self, params: Any, state: Any) -> Obs: ...


def with_feature_dim(world, feature_dim: int):
    """``world`` with every setting kept but the number of features it observes (a terrain-oracle ceiling's one-hot
    world: same dynamics, so its runs pair with ``world``'s seed by seed). The analytic worlds bind it as their
    ``with_feature_dim`` method."""
    other = copy.copy(world)
    other.feature_dim = int(feature_dim)
    return other
