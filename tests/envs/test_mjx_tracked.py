"""The MJX tracked vehicle: parity with MuJoCo C, emergent slip, per-wheel terrain friction, degradation, stability.

Every closed-loop test here runs through ONE jitted, vmapped 1-second rollout (4 worlds x 20 control steps)
on one flat scene, so the suite pays MJX's CPU compile time once; tests vary only the params' values.
"""
import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import mjx_constants as C
from envs.mjx_scenes import TERRAINS, flat_scene, patch_map
from envs.mjx_tracked import MjxTrackedWorld, longitudinal_slip, native_rollout, paper_degradation

B, T = 4, 20          # worlds per batch, control steps per chunk (1 s)
NAMES = ("concrete", "grass", "sand", "ice")
CONCRETE, ICE = 0, 3


@functools.lru_cache(maxsize=None)
def tracked_sim():
    """(world, reset, chunk): the one compiled rollout of this module, also run by
    tests/envs/test_mjx_randomization.py (same process: the same jitted functions; other xdist worker: the same
    program, so a persistent-cache hit)."""
    world = MjxTrackedWorld(flat_scene(terrain_names=NAMES))

    def chunk(params, state, us):
        def f(s, u):
            s = world.step(params, s, u)
            o = world.observe(params, s)
            return s, dict(pose=o.pose, v=o.v, wheels=world.wheel_surface_speed(s), cmd=s.track_cmd,
                           features=o.features, terrain=o.terrain, qpos_xy=s.data.qpos[:2])
        return jax.lax.scan(f, state, us)

    return world, jax.jit(jax.vmap(world.reset)), jax.jit(jax.vmap(chunk))


@pytest.fixture(scope="module")
def sim():
    return tracked_sim()


# The sensor and servo leaves in their full shapes and float32 (their defaults are weak-typed scalars), as
# tests/envs/test_mjx_randomization.py sets them: the same values, and every caller's batch has the argument types
# of the one compiled chunk.
_SHAPED = dict(pose_noise_std=(3,), vel_noise_std=(2,), vel_bias=(2,), servo_gain=(), cmd_delay=())


def batch(params_list):
    params_list = [p.replace(**{k: jnp.broadcast_to(jnp.asarray(getattr(p, k), jnp.float32), shape)
                                for k, shape in _SHAPED.items()}) for p in params_list]
    return jax.tree.map(lambda *x: jnp.stack(x), *params_list)


def run(sim, params_list, us, seconds=1):
    """us: (B, 2) constant or (B, T, 2) per step; returns final state and logs concatenated over chunks."""
    world, reset, chunk = sim
    pb = batch(params_list)
    state = reset(pb, jax.random.split(jax.random.PRNGKey(0), B))
    us = jnp.asarray(us, jnp.float32)
    if us.ndim == 2:
        us = jnp.broadcast_to(us[:, None], (B, T, 2))
    logs = []
    for _ in range(seconds):
        state, log = chunk(pb, state, us)
        logs.append(jax.tree.map(np.asarray, log))
    return state, {k: np.concatenate([lg[k] for lg in logs], axis=1) for k in logs[0]}


def uniform(world, terrain_id, **kw):
    shape = world.scene.terrain_map.shape
    return world.default_params(terrain_map=np.full(shape, terrain_id, np.int32), **kw)


# ------------------------------------------------------------------------------------------ model facts

def test_mjcf_is_a_small_pair_only_contact_model():
    m = mujoco.MjModel.from_xml_path(str(C.ASSET_PATH))
    ids = C.resolve_ids(m)
    assert m.body_subtreemass[ids.chassis_body] == pytest.approx(17.0)
    assert len(ids.wheel_geoms) == 8 and np.all(m.geom_type[ids.wheel_geoms] == mujoco.mjtGeom.mjGEOM_SPHERE)
    # no contype/conaffinity collisions at all: the only contacts are the 8 explicit wheel-floor pairs
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert m.npair == 8 and sorted(ids.pair_wheel) == list(range(8))
    assert m.nu == 8 and np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_FILTEREXACT)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.timestep == pytest.approx(0.005)
    assert 2 * ids.half_track_width + 0.08 == pytest.approx(0.40)   # paper: GVR-Bot about 0.40 m wide


# ---------------------------------------------------------------------------------------------- parity

def test_mjx_matches_native_mujoco_over_one_second(sim):
    """MJX (float32) vs MuJoCo C mj_step (float64): same model, controls, friction updates, 200 physics steps.

    Tolerance 1e-4 m / 1e-4 rad / 1e-3 m/s. Both run the same Newton solver (4 iterations) on the same
    contacts, so the gap is float32 round-off (~1e-7 relative per operation) carried through 200 steps of
    frictional contact; measured on this CPU: <= 3e-7 m, <= 7e-6 rad (turning in place, wheels scrubbing),
    <= 3e-5 m/s. The margin covers other CPUs/XLA versions; a modelling or solver mismatch (e.g. C's
    implicitfast vs MJX's implicit integrator, 5 mm in 1 s) fails it.
    """
    world = sim[0]
    t = np.arange(T) * world.dt
    us = np.stack([
        np.stack([np.full(T, 0.8), np.zeros(T)], -1),                       # straight
        np.stack([0.5 + 0.2 * np.sin(2 * t), 0.8 * np.cos(3 * t)], -1),     # weaving
        np.stack([np.zeros(T), np.full(T, 2.0)], -1),                       # turn in place
        np.stack([np.full(T, -0.6), np.linspace(-1.5, 1.5, T)], -1),        # reversing while turning
    ])
    p = world.default_params()
    _, log = run(sim, [p] * B, us)
    for b in range(B):
        poses, vs, _ = native_rollout(world, p, us[b])
        np.testing.assert_allclose(log["pose"][b, :, :2], poses[1:, :2], atol=1e-4)
        np.testing.assert_allclose(log["pose"][b, :, 2], poses[1:, 2], atol=1e-4)
        np.testing.assert_allclose(log["v"][b], vs[1:], atol=1e-3)
    assert np.abs(log["pose"][0, -1, 0]) > 0.5      # it moved: the comparison is not of two vehicles at rest


# ------------------------------------------------------------------------------------------------ slip

def test_longitudinal_slip_grows_as_friction_falls(sim):
    """Full-speed straight run (u_v = 1 m/s, 3 s): kappa of `eq:slip` increases as mu falls; on the grippy
    terrain the steady speed is within 5% of the command (servo droop and contact sinkage, no slip)."""
    world = sim[0]
    mus = [0.9, 0.3, 0.15, 0.08]
    params = [uniform(world, CONCRETE).replace(terrain_friction=jnp.full(4, mu, jnp.float32)) for mu in mus]
    _, log = run(sim, params, np.tile([1.0, 0.0], (B, 1)), seconds=3)
    v = log["v"][:, -10:, 0].mean(1)
    kappa = np.asarray(longitudinal_slip(v, log["wheels"][:, -10:].mean((1, 2))))
    assert np.all(np.diff(kappa) > -1e-3), kappa               # non-decreasing as mu falls
    assert kappa[-1] > kappa[1] + 0.3 and kappa[2] > kappa[1] + 0.05, kappa
    assert abs(kappa[0]) < 0.02 and abs(v[0] - 1.0) < 0.05, (kappa, v)


def test_softer_contact_shear_gives_more_slip_and_a_speed_independent_gain(sim):
    """Creep under traction grows with the friction constraint's time constant; against a viscous resistance
    it is a fixed fraction of the speed, so v = eta u: the B scaling of `sec:simulation` emerges."""
    world = sim[0]
    shears = [0.02, 0.2, 0.4, 0.4]
    params = [uniform(world, CONCRETE).replace(terrain_shear=jnp.full(4, tc, jnp.float32),
                                               terrain_resistance=jnp.full(4, 60.0, jnp.float32)) for tc in shears]
    _, log = run(sim, params, np.array([[0.5, 0.0], [0.5, 0.0], [0.5, 0.0], [1.0, 0.0]]), seconds=3)
    v = log["v"][:, -10:, 0].mean(1)
    kappa = np.asarray(longitudinal_slip(v, log["wheels"][:, -10:].mean((1, 2))))
    assert kappa[0] < 0.03 and kappa[1] > kappa[0] + 0.02 and kappa[2] > kappa[1] + 0.03, kappa
    assert kappa[3] == pytest.approx(kappa[2], abs=0.01), kappa     # same slip ratio at twice the speed


def test_longitudinal_slip_formula():
    np.testing.assert_allclose(longitudinal_slip(jnp.array([1.0, 0.5]), jnp.array([1.0, 1.0])), [0.0, 1.0])
    assert np.isfinite(longitudinal_slip(0.0, 1.0))


# ---------------------------------------------------------------------------------- per-wheel friction

def _split_map(world):
    """Ice where y > 0, concrete where y < 0."""
    s = world.scene
    hm, wm = s.terrain_map.shape
    rows = np.arange(hm)[:, None] * np.ones((1, wm))
    y = s.origin[1] + (rows + 0.5) * s.cell_size
    return world.default_params(terrain_map=np.where(y > 0, ICE, CONCRETE).astype(np.int32))


def test_wheel_friction_follows_the_terrain_map(sim):
    """A wheel over ice gets ice's friction, in the contacts MJX solves and in native MjData.contact."""
    world = sim[0]
    split = _split_map(world)
    poses = [(0.0, 0.0, 0.0), (0.0, 0.0, np.pi), (0.0, 2.0, 0.0), (0.0, -2.0, 0.0)]
    params = [split.replace(init_pose=jnp.asarray(q, jnp.float32)) for q in poses]
    state, log = run(sim, params, np.tile([0.05, 0.0], (B, 1)))
    left = C.resolve_ids(world.mj_model).wheel_is_left
    mu_ice, mu_con = TERRAINS["ice"].friction, TERRAINS["concrete"].friction
    expect = [np.where(left, mu_ice, mu_con), np.where(left, mu_con, mu_ice), np.full(8, mu_ice), np.full(8, mu_con)]
    contact = state.data._impl.contact
    for b in range(B):
        wheel_of_geom = {int(g): i for i, g in enumerate(world.ids.wheel_geoms)}
        got = np.zeros(8)
        for g, f in zip(np.asarray(contact.geom[b]), np.asarray(contact.friction[b])):
            w = wheel_of_geom[int(g[1]) if int(g[1]) in wheel_of_geom else int(g[0])]
            got[w] = f[0]
            assert f[1] == pytest.approx(f[0])
        np.testing.assert_allclose(got, expect[b], rtol=1e-6)
        # native MuJoCo with the same per-pair friction reports the same contact friction
        sb = jax.tree.map(lambda x: x[b], state)
        pb = params[b]
        m = copy.deepcopy(world.mj_model)
        m.pair_friction[:] = np.asarray(world.terrain_model(pb, sb.data.qpos).pair_friction)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(sb.data.qpos)
        mujoco.mj_forward(m, d)
        assert d.ncon == 8
        native = {wheel_of_geom[int(c.geom2) if int(c.geom2) in wheel_of_geom else int(c.geom1)]: c.friction[0]
                  for c in d.contact}
        np.testing.assert_allclose([native[w] for w in range(8)], expect[b], rtol=1e-6)
    # the vehicle straddling the boundary sees the mean of the ice and concrete feature cells
    f = np.asarray(params[0].feature_map)
    assert not np.allclose(f[0, 0], f[-1, 0])
    mixed = log["features"][0, -1]
    assert np.linalg.norm(mixed - log["features"][2, -1]) > 1e-3 and np.linalg.norm(mixed - log["features"][3, -1]) > 1e-3
    assert list(log["terrain"][2:, -1]) == [ICE, CONCRETE]


def test_ice_track_slips_more_than_concrete_track(sim):
    """Left track on ice, right on concrete, straight command: the vehicle yaws toward the ice side."""
    world = sim[0]
    _, log = run(sim, [_split_map(world)] + [uniform(world, CONCRETE)] * 3, np.tile([1.0, 0.0], (B, 1)), seconds=2)
    assert log["pose"][0, -1, 2] > 0.05           # slower left track -> yaw to the left (positive)
    assert abs(log["pose"][1, -1, 2]) < 1e-3


# ----------------------------------------------------------------------------------------- degradation

def test_degradation_function_is_a_square_wave(sim):
    world = sim[0]
    deg = paper_degradation()
    tracks = jnp.array([0.5, 0.5])
    for t, right in [(0.0, 0.15), (1.45, 0.15), (1.55, 0.5), (2.99, 0.5), (3.0, 0.15), (4.6, 0.5)]:
        np.testing.assert_allclose(world.degrade(deg, jnp.float32(t), tracks), [0.5, right], atol=1e-6)
    np.testing.assert_allclose(world.degrade(deg.replace(enabled=jnp.float32(0.0)), 0.1, tracks), tracks)


def test_degradation_really_slows_the_right_track_by_70_percent(sim):
    """Measured wheel surface speeds, not just commands: right/left = 0.3 at the end of an 'on' half period."""
    world = sim[0]
    p = uniform(world, CONCRETE)
    _, log = run(sim, [p.replace(degradation=paper_degradation()), p] + [p] * 2, np.tile([0.5, 0.0], (B, 1)),
                 seconds=3)
    t = (np.arange(3 * T) + 1) * world.dt        # time at the end of each logged step
    on_end = np.argmin(np.abs(t - 1.5))          # the step that ran during t in [1.45, 1.5): fault on
    off_end = np.argmin(np.abs(t - 3.0))         # fault off over [1.5, 3)
    cmd = log["cmd"][0]
    assert cmd[on_end - 1, 1] == pytest.approx(0.3 * cmd[on_end - 1, 0], rel=1e-5)
    assert cmd[off_end - 1, 1] == pytest.approx(cmd[off_end - 1, 0], rel=1e-5)
    wl, wr = log["wheels"][0, on_end - 1]
    # the P speed servo droops a little as the ground drags the slowed track along (measured ~0.33)
    assert wr / wl == pytest.approx(0.3, abs=0.05)
    wl, wr = log["wheels"][0, off_end - 1]
    assert wr / wl == pytest.approx(1.0, abs=0.03)
    healthy = log["wheels"][1, on_end - 1]
    assert healthy[1] / healthy[0] == pytest.approx(1.0, abs=0.01)


# ------------------------------------------------------------------------------------------- stability

@pytest.mark.slow
def test_no_nan_over_60_s_at_the_largest_commanded_speeds(sim):
    """60 s at the track speed limit (2 m/s) forward, backward, spinning, and both, over mixed terrain."""
    world = sim[0]
    p = world.default_params(terrain_map=patch_map(world.scene.terrain_map.shape, 4, seed=1))
    hw = world.ids.half_track_width
    us = np.array([[2.0, 0.0], [-2.0, 0.0], [0.0, 2.0 / hw], [2.0, 2.0 / hw]])
    state, log = run(sim, [p] * B, us, seconds=60)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(jax.tree.map(np.asarray, state.data)))
    assert np.all(np.isfinite(log["pose"])) and np.all(np.isfinite(log["v"]))
    assert np.all(np.abs(log["v"][..., 0]) < 2.5)
    z = np.asarray(state.data.qpos[:, 2])
    assert np.all(np.abs(z - 0.075) < 0.01), z      # still on the ground, not launched or sunk
    assert np.linalg.norm(log["pose"][0, -1, :2]) > 20.0   # and it really drove (slipping on sand and ice)


# ------------------------------------------------------------------------------------------- validation

def test_bad_inputs_raise_before_tracing(sim):
    world = sim[0]
    p = world.default_params()
    state = jax.tree.map(lambda x: x[0], sim[1](batch([p] * B), jax.random.split(jax.random.PRNGKey(0), B)))
    with pytest.raises(ValueError, match="shape"):
        world.step(p, state, jnp.zeros(3))
    with pytest.raises(ValueError, match="unknown terrain id"):
        world.default_params(terrain_map=jnp.full(p.terrain_map.shape, 7, jnp.int32),
                             feature_map=p.feature_map)
    with pytest.raises(ValueError, match="terrain ids must be in"):          # rebuilding features checks too
        world.default_params(terrain_map=np.full(p.terrain_map.shape, -1, np.int32))
    with pytest.raises(ValueError, match="friction"):
        world.default_params(terrain_friction=jnp.array([0.9, 0.0, 0.3, 0.1]))
    with pytest.raises(ValueError, match="shear"):
        world.default_params(terrain_shear=jnp.array([0.02, 0.001, 0.3, 0.1]))
    with pytest.raises(ValueError, match="factor"):
        world.default_params(degradation=paper_degradation().replace(factor=jnp.float32(1.5)))
    with pytest.raises(ValueError, match="multiple"):
        MjxTrackedWorld(world.scene, dt=0.052)
    with pytest.raises(ValueError, match="terrain ids must be in"):
        flat_scene(terrain_map=np.full((4, 4), 9))
    with pytest.raises(ValueError, match="unknown terrain"):
        flat_scene(terrain_names=("concrete", "lava"))


def test_control_times_is_the_clock_that_step_advances(sim):
    """`control_times` (used by the experiments' diagnostics) reproduces the float32 state.t of real steps."""
    world = sim[0]
    state, _ = run(sim, [uniform(world, CONCRETE)] * B, np.zeros((B, 2)), seconds=2)
    times = np.asarray(world.control_times(2 * T + 1))
    np.testing.assert_array_equal(np.asarray(state.t), np.full(B, times[-1]))
    assert times[-1] != np.float32((2 * T) * world.dt)     # k * dt is not the world's clock
