"""Bad inputs raise ValueError naming the field, before anything is traced."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tracked_analytic import TrackedAnalyticWorld
from magic_jax.rollout import run_monte_carlo
from magic_jax.vehicle import VehicleParams
from tests.helpers import velocity_reference_fn, world_and_controller

T = 20


def _run(cp=None, wp=None, world=None, keys=None, n_steps=T):
    w0, wp0, cp0 = world_and_controller()
    world = world or w0
    keys = jax.random.split(jax.random.key(0), 2) if keys is None else keys
    return run_monte_carlo(world, wp or wp0, cp or cp0, velocity_reference_fn(T, world.dt), keys, n_steps)


def _cp(**kw):
    return world_and_controller(**kw)[2]


def _adapt(cp, **kw):
    return cp.replace(adaptation=cp.adaptation.replace(**kw))


BAD = {
    "law.k_d": lambda: _cp(k_d=[0.05, 0.0]),
    "law.k_d ": lambda: _cp(k_d=[-0.05, 0.1]),
    "adaptation.gamma0": lambda: _cp(gamma0=-0.01),
    "adaptation.Q": lambda: _adapt(_cp(), Q=jnp.array([[1.0, 0.5, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])),
    "adaptation.R": lambda: _cp(R=[0.1, 0.0]),
    "adaptation.R ": lambda: _adapt(_cp(), R=jnp.eye(3)),
    "adaptation.lam": lambda: _cp(lam=-0.1),
    "dt must be > 0": lambda: _cp().replace(dt=jnp.asarray(0.0)),
    "dt must be a scalar": lambda: _cp().replace(dt=jnp.array([0.05, 0.05])),
    "theta_prior": lambda: _cp().replace(theta_prior=jnp.zeros(3)),
    "basis shape": lambda: _cp().replace(theta0=jnp.zeros(3), theta_prior=jnp.zeros(3),
                                         adaptation=_cp().adaptation.replace(gamma0=jnp.eye(3), Q=jnp.eye(3))),
    "law.A contains NaN": lambda: _cp().replace(law=_cp().law.replace(A=jnp.full((2, 2), jnp.nan))),
    "law.B contains inf": lambda: _cp().replace(law=_cp().law.replace(B=jnp.array([[jnp.inf, 0.0], [0.0, 1.0]]))),
    "theta0 contains inf": lambda: _cp().replace(theta0=jnp.full(4, jnp.inf)),
    "lpf_alpha must be a scalar": lambda: _cp(lpf_alpha=[0.5, 0.5]),
    "u_min must be a scalar or have shape": lambda: _cp(u_min=[-1.0, -1.0, -1.0]),
    "u_min": lambda: _cp(u_min=1.0, u_max=-1.0),
}


@pytest.mark.parametrize("field", list(BAD))
def test_bad_controller_params_name_the_field(field):
    with pytest.raises(ValueError, match="^" + field.strip().replace(".", r"\.")):
        _run(cp=BAD[field]())


def test_bad_vehicle_params_name_the_field():
    _, wp, _ = world_and_controller()
    with pytest.raises(ValueError, match=r"vehicle\.tau_v"):
        _run(wp=wp.replace(vehicle=VehicleParams(tau_v=-0.5)))
    with pytest.raises(ValueError, match=r"vehicle\.k2"):
        _run(wp=wp.replace(vehicle=VehicleParams(k2=float("nan"))))


def test_bad_dt_and_steps_and_keys():
    with pytest.raises(ValueError, match="dt"):
        TrackedAnalyticWorld(dt=0.0)
    with pytest.raises(ValueError, match="dt"):
        _run(world=TrackedAnalyticWorld(dt=0.01))
    with pytest.raises(ValueError, match="n_steps"):
        _run(n_steps=0)
    with pytest.raises(ValueError, match="keys"):
        _run(keys=jnp.zeros((2, 3, 4), jnp.uint32))


def test_bad_terrain_and_reference_name_the_field():
    from magic_jax.reference import PositionGains, PositionReference, line_trajectory

    world, wp, cp = world_and_controller()
    with pytest.raises(ValueError, match=r"terrain\.eta"):
        _run(wp=wp.replace(terrain=wp.terrain.replace(eta=jnp.array([-0.5]))))
    bad_ref = PositionReference(trajectory=line_trajectory([0.0, 0.0], 0.0, 0.5),
                                gains=PositionGains(k_p=jnp.array([0.8, -0.8])))
    keys = jax.random.split(jax.random.key(0), 2)
    with pytest.raises(ValueError, match=r"reference\.gains\.k_p"):
        run_monte_carlo(world, wp, cp, lambda k: bad_ref, keys, T)
    with pytest.raises(ValueError, match="keys"):
        _run(keys=jax.random.key(0))


def test_diagonal_law_needs_diagonal_gamma0_and_Q():
    q = jnp.eye(4).at[0, 1].set(0.1).at[1, 0].set(0.1)
    with pytest.raises(ValueError, match=r"adaptation\.Q must be diagonal"):
        _run(cp=_adapt(_cp(law="diagonal"), Q=q))


def test_diagonal_law_needs_diagonal_gamma0():
    cp = _adapt(_cp(law="diagonal"), gamma0=jnp.array([[1.0, 0.1, 0, 0], [0.1, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]))
    with pytest.raises(ValueError, match="gamma0"):
        _run(cp=cp)


def test_good_params_run():
    traj = _run()
    assert np.isfinite(np.asarray(traj.pose)).all()
