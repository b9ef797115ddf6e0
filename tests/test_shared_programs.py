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
    make_ref.draw_apart = True              # as experiments.harness.VelocityReferenceFn says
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


def test_only_makers_that_ask_are_drawn_apart():
    from experiments.harness import VelocityReferenceFn
    from magic_jax.rollout import FixedReference, draws_apart

    world, wp, cp = world_and_controller()
    closure = velocity_reference_fn(T, world.dt)            # a plain maker stays inside the loop, as before
    assert not draws_apart(closure)
    assert draws_apart(VelocityReferenceFn((0.0, 1.0), (-0.5, 0.5), (2.0, 6.0), 0.5, T, world.dt))
    assert not draws_apart(FixedReference(closure(jax.random.key(0))))

    class Redraw:
        def __call__(self, params, key):
            return params

        def reference(self, reference, params, key):
            return reference

    closure.draw_apart = True
    assert not draws_apart(closure, Redraw())   # a randomisation that redraws the reference keeps it inside
    del closure.draw_apart
    before = {k for k in rollout._CACHE if k[0] == "drawn"}
    run_monte_carlo(world, wp, cp, closure, jax.random.split(jax.random.key(1), 2), T)
    assert {k for k in rollout._CACHE if k[0] == "drawn"} == before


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



def test_concrete_gains_are_built_on_the_host_with_the_values_jax_gives():
    from magic_jax.control import as_matrix

    diag, scaled = as_matrix(np.arange(1.0, 8.0), 7), as_matrix(-0.3, 7)
    np.testing.assert_array_equal(np.asarray(diag), np.asarray(jnp.diag(jnp.arange(1.0, 8.0, dtype=jnp.float32))))
    np.testing.assert_array_equal(np.asarray(scaled), np.asarray(jnp.float32(-0.3) * jnp.eye(7)))
    np.testing.assert_array_equal(np.signbit(np.asarray(scaled)), np.signbit(np.asarray(jnp.float32(-0.3) * jnp.eye(7))))
    assert diag.dtype == scaled.dtype == jnp.float32
    traced = jax.jit(lambda g: as_matrix(g, 3))(jnp.float32(0.5))      # under jit: JAX's own ops
    np.testing.assert_array_equal(np.asarray(traced), 0.5 * np.eye(3, dtype=np.float32))


def test_a_checkpoint_template_holds_the_shapes_of_a_real_initialisation_and_no_values():
    from magic_jax.networks import init_mlp_basis

    kw = dict(n=2, m=2, n_theta=4, x_dim=2, feature_dim=3, hidden=(8, 8))
    abstract = init_mlp_basis(jax.random.key(5), abstract=True, **kw)
    real = init_mlp_basis(jax.random.key(5), **kw)
    assert jax.tree.structure(abstract) == jax.tree.structure(real)
    assert all(isinstance(a, jax.ShapeDtypeStruct) for a in jax.tree.leaves(abstract.params))
    for a, r in zip(jax.tree.leaves(abstract), jax.tree.leaves(real), strict=True):
        assert (a.shape, a.dtype) == (r.shape, r.dtype)


def _block_world(features_dim=5):
    """The tracked vehicle on a 4 m x 8 m map of 2 m blocks of 3 terrains with random per-cell features (a stand-in
    for an encoder's), starting where it crosses boundaries within the run."""
    from envs.terrain import TerrainMap, block_layout
    from envs.tracked_analytic import TrackedAnalyticWorld

    world = TrackedAnalyticWorld(dt=0.05, feature_dim=features_dim)
    ids = block_layout((16, 32), (2, 4), 3)
    feats = jax.random.normal(jax.random.key(7), (16, 32, features_dim))
    terrain = TerrainMap(terrain_ids=ids, features=feats, eta=jnp.asarray([1.0, 0.6, 0.35]),
                         cell_size=jnp.asarray(0.25), origin=jnp.zeros(2))
    wp = world.default_params(terrain=terrain).replace(start_box=jnp.asarray([1.5, 6.5, 1.0, 3.0]))
    return world, wp


def test_constant_phi_runs_bit_for_bit_with_the_ceilings_world_and_shares_its_program():
    """`experiments.harness.constant_on_ceiling_world`: PD and constant Phi in the oracle basis's form, run with the
    one-hot world of the terrain-oracle ceiling, give the runs they give with the experiment's world bit for bit
    (the features enter only the controller; on one-hot features and the two tracks' mean of them the basis is
    constant Phi exactly), and they and the oracle compile one closed loop."""
    from experiments.harness import constant_on_ceiling_world
    from experiments.sim_study import oracle_world
    from magic_jax.basis import terrain_oracle_basis

    world, wp = _block_world()
    _, _, cp = world_and_controller(gamma0=1.0)
    controllers = {"pd": cp.replace(config=cp.config.replace(enabled=jnp.asarray(False))), "constant_phi": cp}
    ow, owp = oracle_world(world, wp)
    moved, kept = constant_on_ceiling_world(controllers, int(owp.terrain.features.shape[-1]))
    assert set(moved) == {"pd", "constant_phi"} and kept == {}
    oracle = cp.replace(basis=terrain_oracle_basis(cp.law.B, owp.terrain.eta), theta0=jnp.ones(4))
    make_ref = velocity_reference_fn(T, world.dt, v_range=(0.5, 1.0))
    make_ref.draw_apart = True
    keys = jax.random.split(jax.random.key(5), 6)
    for name, c in controllers.items():
        own = run_monte_carlo(world, wp, c, make_ref, keys, T)
        _identical(own, run_monte_carlo(ow, owp, moved[name], make_ref, keys, T))
    terrain = np.asarray(own.terrain)
    assert (terrain[:, 1:] != terrain[:, :-1]).any()          # the runs cross boundaries (where E mixes two one-hots)
    run_monte_carlo(ow, owp, oracle, make_ref, keys, T)
    (loop,) = _drawn_loops(ow)
    assert loop._cache_size() == 1                        # PD, constant Phi and the ceiling: one program


def test_constant_as_feature_linear_is_constant_phi_on_one_hot_features_and_their_means():
    from magic_jax.basis import ConstantBasis, constant_as_feature_linear, constant_phi, terrain_oracle_basis

    const = constant_phi(2, 2)
    fl = constant_as_feature_linear(const, 3)
    x, call = jnp.zeros(2), jax.jit(lambda basis, x, e: basis(x, e))    # as the compiled loop evaluates it
    for e in ([1.0, 0, 0], [0, 0, 1.0], [0.5, 0.5, 0], [0, 0.5, 0.5]):
        np.testing.assert_array_equal(np.asarray(call(fl, x, jnp.asarray(e))), np.asarray(const.matrices))
    np.testing.assert_allclose(np.asarray(fl(x, jnp.asarray([2.0, 1.0, 0.0]))), 3 * np.asarray(const.matrices))
    with pytest.raises(ValueError, match="ConstantBasis"):
        constant_as_feature_linear(terrain_oracle_basis(jnp.eye(2), jnp.ones(3)), 3)
    with pytest.raises(ValueError, match="feature_dim"):
        constant_as_feature_linear(ConstantBasis(matrices=jnp.ones((2, 1, 2))), 0)


def test_the_cars_constant_phi_runs_bit_for_bit_with_the_ceilings_world():
    """The car as `experiments.ackermann` runs it (its circle, per-seed BoundaryLayout re-tiling the features): PD
    and constant Phi on the one-hot ceiling world, in the oracle basis's form, give the runs they give with the car's
    learned-texture features, bit for bit, for runs that cross the concrete | grass boundary."""
    from experiments import ackermann as car
    from experiments.harness import constant_on_ceiling_world, seed_keys
    from magic_jax.rollout import FixedReference

    config = car.default_config()
    world, params = car.build_world(config)
    _, ref = car.circle_reference(config, config.speed)
    params = car.circle_start(config, params, config.speed)
    ow, op = car.oracle_world(world, params)
    assert ow == world.with_feature_dim(op.terrain.features.shape[-1]) and ow.v_blend == world.v_blend
    controllers = car.make_controllers(config, car.nominal_law(config, params.car))
    moved, kept = constant_on_ceiling_world(controllers, int(op.terrain.features.shape[-1]))
    assert set(moved) == {"pd", "constant_phi"} and kept == {}
    layout = car.BoundaryLayout(config.layout_angle_deg, config.layout_shift_m)
    keys = seed_keys([0, 1, 2, 3])
    for name, cp in controllers.items():
        own = run_monte_carlo(world, params, cp, FixedReference(ref), keys, T, randomize=layout)
        _identical(own, run_monte_carlo(ow, op, moved[name], FixedReference(ref), keys, T, randomize=layout))
    terrain = np.asarray(own.terrain)
    assert (terrain[:, 1:] != terrain[:, :-1]).any()
