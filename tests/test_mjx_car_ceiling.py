"""The MJX car's ceiling rows (`experiments.mjx_ackermann`): one-hot features that the per-seed layout keeps one-hot,
and eta per terrain from the identified cornering stiffness."""
import jax
import numpy as np

from experiments import mjx_ackermann as m


def test_oracle_world_features_are_the_one_hot_terrain_before_and_after_the_seeds_layout():
    cfg = m.default_config()
    world, params = m.build_world(cfg)
    ow, op = m.oracle_world(world, params)
    assert ow.feature_dim == len(cfg.terrains)
    np.testing.assert_array_equal(op.terrain_map, params.terrain_map)       # same layout, same car and noise
    np.testing.assert_array_equal(op.obs_noise_std, params.obs_noise_std)
    for key in range(3):
        p = m.MjxBoundaryLayout(cfg.layout_angle_deg, cfg.layout_shift_m)(op, jax.random.key(key))
        fm = np.asarray(p.feature_map)
        np.testing.assert_array_equal(fm.sum(-1), 1.0)
        np.testing.assert_array_equal(fm.argmax(-1), np.asarray(p.terrain_map))


def test_oracle_eta_is_the_identified_stiffness_at_the_circle_speed_over_the_nominal():
    cfg = m.default_config().replace(speed=1.5)
    sysid = {"cornering": {"concrete": [{"v_x": 2.0, "C_y": 200.0}, {"v_x": 1.0, "C_y": 100.0}],
                           "grass": [{"v_x": 1.0, "C_y": 60.0}, {"v_x": 2.0, "C_y": 120.0}]},
             "C_y_nominal": 150.0}
    np.testing.assert_allclose(m.oracle_eta(cfg, sysid), [1.0, 0.6], rtol=1e-6)
