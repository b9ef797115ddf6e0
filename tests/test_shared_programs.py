"""One compiled closed loop for the controllers an experiment runs (`magic_jax.rollout.run_monte_carlo`): the seeds'
references are drawn in a program of their own, and adaptation on/off (``AdaptationConfig.enabled``) and the
control-matrix projection (a finite ``projection_rho``) are switched by leaves, not by separate programs. The runs
are the ones the loop with everything inside computes, bit for bit."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax import rollout
from magic_jax.control import init_controller
from magic_jax.rollout import monte_carlo, run_monte_carlo
from magic_jax.validation import validate_controller
from tests.helpers import ref_of, velocity_reference_fn, world_and_controller

T = 80


def _drawn_loops(world):
    return [f for k, f in rollout._CACHE.items() if k[0] == "drawn" and k[1] is world and k[3] == T]


def _identical(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_adaptive_held_and_projected_controllers_share_one_program_and_match_the_loop_drawing_inside():
    world, wp, cp = world_and_controller(eta=0.6, gamma0=1.0)      # slip the nominal model misses: theta moves
    held = cp.replace(config=cp.config.replace(enabled=jnp.asarray(False)))
    projected = cp.replace(adaptation=cp.adaptation.replace(projection_rho=jnp.float32(0.05)))
    make_ref = velocity_reference_fn(T, world.dt, v_range=(0.2, 1.0))
    keys = jax.random.split(jax.random.key(3), 4)
    inline = jax.jit(lambda wp, cp, keys: monte_carlo(world, wp, cp, make_ref, keys, T))
    trajs = {}
    for name, c in {"adaptive": cp, "held": held, "projected": projected}.items():
        trajs[name] = run_monte_carlo(world, wp, c, make_ref, keys, T)
        _identical(trajs[name], inline(wp, c, keys))       # same runs as the reference drawn inside the loop
    (loop,) = _drawn_loops(world)
    assert loop._cache_size() == 1                          # three controllers, one compiled closed loop
    # what each switch does: held keeps theta_0 and Gamma_0; the projection moves theta; adapting moves both
    np.testing.assert_array_equal(np.asarray(trajs["held"].theta), np.broadcast_to(cp.theta0, trajs["held"].theta.shape))
    np.testing.assert_array_equal(np.asarray(trajs["held"].Gamma),
                                  np.broadcast_to(cp.adaptation.gamma0, trajs["held"].Gamma.shape))
    assert np.abs(np.asarray(trajs["adaptive"].theta[:, -1]) - np.asarray(cp.theta0)).max() > 1e-3
    assert not np.array_equal(np.asarray(trajs["projected"].theta), np.asarray(trajs["adaptive"].theta))
    # the projection's set: ||B_n^-1 Phi theta||_F <= rho at every step (constant Phi: Phi theta = theta as n x m)
    B_n = np.asarray(cp.law.B, np.float64)
    scale = np.linalg.norm(np.linalg.solve(B_n, np.asarray(trajs["projected"].phi_theta, np.float64)), axis=(-2, -1))
    assert scale.max() <= 0.05 * (1 + 1e-4)
    assert np.linalg.norm(np.linalg.solve(B_n, np.asarray(trajs["adaptive"].phi_theta, np.float64)),
                          axis=(-2, -1)).max() > 0.05     # the set is one the adaptive controller leaves


def test_a_switched_off_controller_holds_its_state_in_one_eager_step_too():
    world, wp, cp = world_and_controller()
    held = cp.replace(config=cp.config.replace(enabled=False))      # a Python bool works as well
    state = init_controller(held)
    obs = world.observe(wp, world.reset(wp, jax.random.key(0)))
    _, new, _ = rollout.step_control(held, state, obs, ref_of([0.5, 0.1]))
    _identical(new.adaptation, state.adaptation)


@pytest.mark.parametrize("bad", [1, 0.5, jnp.ones(2, bool), "yes"])
def test_enabled_must_be_one_boolean(bad):
    _, _, cp = world_and_controller()
    with pytest.raises(ValueError, match="config.enabled must be a boolean"):
        validate_controller(cp.replace(config=cp.config.replace(enabled=bad)))
