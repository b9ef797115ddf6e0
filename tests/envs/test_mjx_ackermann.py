"""The MJX Ackermann car (`envs/mjx_ackermann.py`, `assets/car.xml`): constants, geometry, parity with MuJoCo C and
with the analytic car, and what ice under one axle does.

Every closed loop here goes through one jitted, vmapped rollout of T steps and 3 runs, so the module compiles
MJX once.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.ackermann_analytic import AckermannAnalyticWorld
from envs.mjx_ackermann import MjxCarWorld, ackermann_angles, native_rollout, wheel_speeds
from envs.terrain import TerrainMap
from magic_jax.ackermann import GRAVITY, CarParams
from magic_jax.sysid import fit_cornering_stiffness, fit_first_order_gn

T = 60
DT = 0.05


@pytest.fixture(scope="module")
def car():
    world = MjxCarWorld()

    def roll(p, us):
        st = world.reset(p, jax.random.PRNGKey(0))
        v0 = world.body_velocity(st.data.qpos, st.data.qvel)

        def f(st, u):
            st = world.step(p, st, u)
            o = world.observe(p, st)
            return st, (o.pose, o.v, st.delta)

        poses, vs, deltas = jax.lax.scan(f, st, us)[1]
        return poses, jnp.concatenate([v0[None], vs]), deltas

    rollout = jax.jit(jax.vmap(roll))

    def run(params_list, us):
        assert len(params_list) == 3 and us.shape == (3, T, 2)
        P = jax.tree.map(lambda *a: jnp.stack(a), *params_list)
        return [np.asarray(a) for a in rollout(P, jnp.asarray(us, jnp.float32))]

    return world, run


def _held(rng, lo, hi, n, hold=(4, 16)):
    out = []
    while len(out) < n:
        out += [rng.uniform(lo, hi)] * int(rng.integers(*hold))
    return np.array(out[:n])


def test_the_compiled_car_has_the_analytic_cars_constants(car):
    world, _ = car
    ids, ref = world.ids, CarParams()
    assert ids.mass == pytest.approx(float(ref.m), rel=1e-6)
    assert ids.I_z == pytest.approx(float(ref.I_z), rel=2e-3)
    assert ids.l_f == pytest.approx(float(ref.l_f), abs=1e-4)
    assert ids.l_r == pytest.approx(float(ref.l_r), abs=1e-4)
    m = world.mj_model
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in range(m.ngeom))
    assert m.npair == 4


def test_ackermann_geometry_puts_both_front_axles_through_the_turn_centre():
    L, W = 0.531, 0.31
    for delta in (-0.4, -0.1, 0.05, 0.3):
        dl, dr = (float(a) for a in ackermann_angles(jnp.float32(delta), L, W))
        inner, outer = (dl, dr) if delta > 0 else (dr, dl)
        assert abs(inner) > abs(delta) > abs(outer)
        assert 1 / np.tan(abs(outer)) - 1 / np.tan(abs(inner)) == pytest.approx(W / L, rel=1e-4)
    np.testing.assert_allclose(wheel_speeds(jnp.float32(1.7), jnp.float32(0.0), L, W), 1.7, rtol=1e-6)
    s = np.asarray(wheel_speeds(jnp.float32(2.0), jnp.float32(0.3), L, W))
    # rolling without slip: every wheel's speed is its distance from the turn centre times omega
    omega = 2.0 * np.tan(0.3) / L
    R_rear = 2.0 / omega
    np.testing.assert_allclose(s, omega * np.array([np.hypot(R_rear - W / 2, L), np.hypot(R_rear + W / 2, L),
                                                    R_rear - W / 2, R_rear + W / 2]), rtol=1e-5)


def test_mjx_matches_mujoco_c_through_a_turn(car):
    world, run = car
    p = world.default_params(init_speed=1.5, terrain_map=np.where(np.arange(80) < 42, 0, 1)[None].repeat(80, 0))
    us = np.stack([np.full(T, 1.5), np.where(np.arange(T) >= 10, 0.2, -0.05)], 1)
    poses, vs, _ = run([p] * 3, np.stack([us] * 3))
    n_poses, n_vs = native_rollout(world, p, us)
    assert np.abs(n_poses[-1, :2] - n_poses[0, :2]).max() > 2.0       # it went somewhere, across the boundary
    np.testing.assert_allclose(poses[0], n_poses[1:], atol=2e-3)
    np.testing.assert_allclose(vs[0], n_vs, atol=2e-3)


def test_at_low_speed_the_car_turns_like_the_kinematic_bicycle(car):
    world, run = car
    L = world.ids.l_f + world.ids.l_r
    deltas = (0.1, 0.2, 0.3)
    us = np.stack([np.stack([np.full(T, 0.5), np.full(T, d)], 1) for d in deltas])
    _, vs, _ = run([world.default_params(init_speed=0.5)] * 3, us)
    for i, d in enumerate(deltas):
        v_x, omega = vs[i, -10:, 0].mean(), vs[i, -10:, 2].mean()
        assert omega == pytest.approx(v_x * np.tan(d) / L, rel=0.05)


def test_ice_under_the_front_axle_widens_the_turn_and_under_the_rear_spins_the_car(car):
    world, run = car
    s = 0.08 / 0.9          # ice's friction on concrete ground, wheel by wheel
    scales = ([1, 1, 1, 1], [s, s, 1, 1], [1, 1, s, s])
    params = [world.default_params(init_speed=2.0, wheel_mu_scale=np.array(x, np.float32)) for x in scales]
    us = np.stack([np.stack([np.full(T, 2.0), np.where(np.arange(T) >= 10, 0.25, 0.0)], 1)] * 3)
    _, vs, _ = run(params, us)
    radius = vs[:, -10:, 0].mean(1) / vs[:, -10:, 2].mean(1)
    assert radius[1] > 1.15 * radius[0]                   # front slides: understeer, a wider circle
    assert vs[2, -10:, 2].mean() > 1.5 * vs[0, -10:, 2].mean()   # rear slides: oversteer, yaw rate runs away
    assert np.abs(vs[2, -1, 1]) > 5 * np.abs(vs[0, -1, 1])         # ... with the car going sideways


def test_mjx_matches_the_analytic_car_with_the_identified_stiffness_and_lag(car):
    """Identify tau_v and C_y(1.5 m/s) from MJX logs (one set of inputs), then drive the analytic car with them on
    another input sequence: at small steering angles omega agrees to 10 % RMS (of its RMS) and v_y to 30 %.

    v_y is the looser one: the paper's one-parameter model cannot fit both the MJX car's yaw transient and its
    steady sideslip, which is nearly kinematic (v_y / omega = 0.239 m at 1.5 m/s against l_r = 0.2585 m, where the
    fitted C_y predicts L / 2 - m v_x^2 / (2 C_y) = 0.20 m)."""
    world, run = car
    rng = np.random.default_rng(3)
    ident_steer, test_steer = _held(rng, -0.05, 0.05, T), _held(rng, -0.05, 0.05, T)
    speed_steps = np.where(np.arange(T) < 30, 1.0, 2.0)
    us = np.stack([np.stack([np.full(T, 1.5), ident_steer], 1), np.stack([np.full(T, 1.5), test_steer], 1),
                   np.stack([speed_steps, np.zeros(T)], 1)])
    p = world.default_params(init_speed=1.5)
    p_step = world.default_params(init_speed=1.0)
    _, vs, deltas = run([p, p, p_step], us)
    ids = world.ids
    L = ids.l_f + ids.l_r
    fit = fit_cornering_stiffness(vs[0, :, 1:], deltas[0], vs[0, :-1, 0], DT, ids.mass, ids.I_z, L)
    assert fit.r2 > 0.9
    lag = fit_first_order_gn(vs[2, :, 0], us[2, :, 0], DT)
    assert 0.15 < lag.tau < 0.5 and lag.r2 > 0.99

    # the analytic car with symmetric-axle stiffness C_y = mu C_S m g / 2 equal to the identified one
    mu = 0.9
    C_S = fit.C_y / (mu * ids.mass * GRAVITY / 2)
    # the knuckles' position servos (kp 100, critically damped) settle in about 10 ms
    car_p = CarParams(m=ids.mass, I_z=ids.I_z, l_f=ids.l_f, l_r=ids.l_r, C_S=C_S, tau_v=lag.tau, tau_delta=0.005)
    terrain = TerrainMap(terrain_ids=jnp.zeros((4, 4), jnp.int32), features=jnp.zeros((4, 4, 1)), eta=jnp.ones(1),
                         cell_size=jnp.float32(10.0), origin=jnp.full(2, -20.0))
    aw = AckermannAnalyticWorld(dt=DT)
    ap = aw.default_params(terrain, [mu], car_p).replace(init_speed=jnp.float32(vs[1, 0, 0]))
    st = aw.reset(ap, jax.random.PRNGKey(0))
    step = jax.jit(aw.step)     # one compile for the T steps (eagerly, each step compiled its lax.scan anew)
    out = []
    for u in us[1]:
        # the analytic servo follows the same rate-limited command; its speed command is the MJX car's
        # achieved speed ratio (rolling radius under sinkage) times u_v
        st = step(ap, st, jnp.asarray([u[0] * lag.gain, u[1]], jnp.float32))
        out.append(np.asarray(st.v))
    out = np.array(out)
    rel = [np.sqrt(np.mean((out[:, j] - vs[1, 1:, j]) ** 2) / np.mean(vs[1, 1:, j] ** 2)) for j in (1, 2)]
    assert rel[1] < 0.10 and rel[0] < 0.30, rel


def test_bad_params_raise_before_tracing(car):
    world, _ = car
    with pytest.raises(ValueError, match="wheel_mu_scale"):
        world.default_params(wheel_mu_scale=np.ones(3, np.float32))
    with pytest.raises(ValueError, match="terrain id"):
        world.default_params(terrain_map=np.full((80, 80), 7, np.int32))
    with pytest.raises(ValueError, match="shear"):
        world.default_params(terrain_shear=np.full(3, 0.001, np.float32))
    with pytest.raises(ValueError, match="multiple of the physics timestep"):
        MjxCarWorld(world.scene, dt=0.0125)


def test_the_mjx_car_experiments_layout_is_a_pure_function_of_the_key():
    from experiments import mjx_ackermann as exp

    config = exp.default_config().replace(map_size_m=4.0)
    world, params = exp.build_world(config)
    same = exp.MjxBoundaryLayout(0.0, 0.0)(params, jax.random.PRNGKey(5))
    np.testing.assert_array_equal(same.terrain_map, params.terrain_map)
    np.testing.assert_allclose(same.feature_map, params.feature_map)
    layout = exp.MjxBoundaryLayout(30.0, 0.5)
    a, b = layout(params, jax.random.PRNGKey(1)), layout(params, jax.random.PRNGKey(1))
    c = layout(params, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a.terrain_map, b.terrain_map)
    assert not np.array_equal(a.terrain_map, c.terrain_map)
    # the features follow the ids: every cell shows its terrain's feature image
    k = np.asarray(c.terrain_map)
    H, W = k.shape
    tiles = np.asarray(params.tiles)
    expect = tiles[k, np.arange(H)[:, None] % tiles.shape[1], np.arange(W)[None, :] % tiles.shape[2]]
    np.testing.assert_allclose(c.feature_map, expect)
    world.validate_params(c)
