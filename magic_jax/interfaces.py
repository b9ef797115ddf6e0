"""The two contracts every vehicle plugs into: what a world shows the controller, and what a law supplies.

``Obs`` is what a world's ``observe`` returns at one control step; it is passed whole to the control law,
so any law reads what it needs (the tracked law reads ``v``; the car's lateral law reads pose and
velocities). ``x`` is the state of the adaptive subsystem, which is also the basis input of Phi(x, E):
for the tracked vehicle x = v = (v_x^B, omega); for the car x = (v_y^B, omega) while v = (v_x^B, v_y^B, omega).

A control law (``VehicleLaw``) is a pytree holding its gains and nominal model as leaves, so sweeps vmap
over them. The composite controller of `magic_jax.control` is generic; per step it asks the law for

* ``nominal(obs) -> (A_n, B_n)``: the nominal model of x_dot = A_n x + B_n u + (Phi theta) u
  (constant for the tracked vehicle, speed dependent for the car), shapes (n, n) and (n, m);
* ``control(obs, ref, B_hat) -> (u, s, singular)``: the adaptive input u (m,), the tracking error s
  (n_s,) that drives the tracking term of the adaptation, and whether the inversion of B_hat was
  regularised; B_hat = B_n + Phi theta_hat;
* ``tracking_regressor(phi, u) -> H_track`` (n_s, n_theta): the rows of H = [Phi_1 u, ..., Phi_k u] that
  s tracks (all of them for the tracked vehicle, the lateral row for the car);
* ``world_input(obs, ref, u) -> u_world``: the input sent to the world (the tracked vehicle sends u; the car
  adds its speed command), and ``adaptive_input(obs, u_world) -> u``, its inverse for logging drives;
* ``constant_nominal() -> (A_n, B_n) | None``: the model when it is constant (residuals of logs then use it
  unbatched).

``n``, ``m`` (sizes, from ``nominal_shapes()``) and ``validate()`` (host-side checks that raise ``ValueError``) complete it.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from magic_jax.basis import regressor


@struct.dataclass
class Obs:
    """What the controller sees at one control step."""

    pose: jnp.ndarray      # (3,) p_x, p_y, psi in the inertial frame
    v: jnp.ndarray         # (n_v,) measured body velocity: (v_x^B, omega) tracked, (v_x^B, v_y^B, omega) car
    x: jnp.ndarray         # (n,) state of the adaptive subsystem and input of Phi(x, E)
    features: jnp.ndarray  # (p,) terrain features under the vehicle (E)
    terrain: jnp.ndarray   # () int32 id of the terrain under the vehicle (-1 if the world has none); for plots only


class VehicleLaw:
    """Default methods of a control law; concrete laws are ``flax.struct.dataclass`` subclasses."""

    @property
    def n(self) -> int:
        A, _ = self.nominal_shapes()
        return A[0]

    @property
    def m(self) -> int:
        _, B = self.nominal_shapes()
        return B[1]

    def nominal_shapes(self):
        raise NotImplementedError

    def nominal(self, obs: Obs):
        raise NotImplementedError

    def control(self, obs: Obs, ref, B_hat):
        raise NotImplementedError

    def tracking_regressor(self, phi, u):
        """All rows of H = [Phi_1 u, ..., Phi_k u] (override for laws whose s has fewer rows)."""
        return regressor(phi, u)

    def world_input(self, obs: Obs, ref, u):
        """The world's input for the adaptive input u (identity unless the law adds channels)."""
        del obs, ref
        return u

    def adaptive_input(self, obs: Obs, u_world):
        """The adaptive input u inside a world input (the inverse of ``world_input``; used to log drives)."""
        del obs
        return u_world

    def constant_nominal(self):
        """(A_n, B_n) if the nominal model does not depend on the observation, else None."""
        return None

    def validate(self) -> None:
        """Host-side checks of the law's gains; raise ``ValueError`` naming the field."""


@struct.dataclass
class ConstantNominal(VehicleLaw):
    """Only a constant nominal model (A_n, B_n), with x = obs.x and u = the world input: enough to log drives."""

    A: jnp.ndarray  # (n, n)
    B: jnp.ndarray  # (n, m)

    def nominal_shapes(self):
        return tuple(jnp.shape(self.A)), tuple(jnp.shape(self.B))

    def nominal(self, obs: Obs):
        del obs
        return self.A, self.B

    def constant_nominal(self):
        return self.A, self.B
