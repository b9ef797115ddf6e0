"""Checkpoints: exact save/restore, resume == uninterrupted, the sidecar, and clear errors."""
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax import checkpoint as ck, dataset, meta_learning as ml


def config(**kw):
    base = dict(steps=40, hidden=(16, 16), window_min_s=1.2, window_max_s=4.0, chunk_s=8.0, chunks_per_step=2,
                batch_windows=16, val_windows=32, log_every=10, eval_every=20, checkpoint_every=20)
    base.update(kw)
    return ml.TrainConfig(**base)


@pytest.fixture(scope="module")
def log():
    # same shapes as test_meta_learning's log, so the generator compiles once per session
    return dataset.synthetic_log(jax.random.key(1), num_trajectories=3, num_steps=1500, feature_dim=5)[0]


def run_info(cfg, log):
    return {"train_config": cfg.to_dict(), "data": {"sha256": dataset.log_hash(log), "feature_dim": log.feature_dim}}


class Interrupt(Exception):
    pass


def test_resume_equals_uninterrupted_and_round_trip_is_exact(log, tmp_path):
    cfg = config()
    # interrupted at step 30 (after the step-20 checkpoint), then rerun: resumes from step 20
    d = tmp_path / "interrupted"

    def stop_at_30(step, metrics):
        if step == 30:
            raise Interrupt

    with pytest.raises(Interrupt):
        ml.train(cfg, log, stop_at_30, ck.TrainCheckpointer(d, run_info(cfg, log)))
    assert ck.read_sidecar(d)["latest_step"] == 20
    steps_seen = []
    resumed = ml.train(cfg, log, lambda s, m: steps_seen.append(s), ck.TrainCheckpointer(d, run_info(cfg, log)))
    assert steps_seen == [30, 40]                      # continued, did not start over
    assert [h["step"] for h in resumed.history] == [0, 10, 20, 30, 40]

    straight = ml.train(cfg, log, None, ck.TrainCheckpointer(tmp_path / "straight", run_info(cfg, log)))
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(straight.state)):
        np.testing.assert_array_equal(a, b)            # params, Adam moments, step: bit for bit
    np.testing.assert_array_equal(resumed.theta_converged, straight.theta_converged)

    # the saved model is exactly the trained one
    basis, info = ck.load_basis(d, n=2, m=2, feature_dim=5)
    for a, b in zip(jax.tree.leaves(basis), jax.tree.leaves(straight.basis)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(info["theta_converged"], straight.theta_converged)
    np.testing.assert_array_equal(info["theta_r"], np.ones(4))
    assert info["step"] == 40
    x, E = jnp.array([0.3, -0.1]), jnp.array([0.5, 0.0, -1.0, 2.0, 0.1])
    np.testing.assert_array_equal(basis(x, E), straight.basis(x, E))

    side = ck.read_sidecar(d)
    assert side["architecture"] == {"type": "mlp", "n": 2, "m": 2, "n_theta": 4, "x_dim": 2, "feature_dim": 5,
                                    "hidden": [16, 16], "activation": "relu"}
    assert side["data"]["sha256"] == dataset.log_hash(log) and side["train_config"] == cfg.to_dict()
    np.testing.assert_allclose(side["normalisation"]["e_std"], np.asarray(basis.e_std), rtol=1e-6)
    assert side["latest_step"] == 40 and len(side["theta_converged"]) == 4
    # rerunning a finished run does nothing more
    again = ml.train(cfg, log, None, ck.TrainCheckpointer(d, run_info(cfg, log)))
    np.testing.assert_array_equal(again.state.params["dense_0"]["kernel"], straight.state.params["dense_0"]["kernel"])


def test_state_round_trip_is_exact(tmp_path):
    state = {"params": {"w": jax.random.normal(jax.random.key(0), (5, 3)), "b": jnp.arange(3.0)},
             "count": jnp.array(7, jnp.int32)}
    basis = ml.networks.init_mlp_basis(jax.random.key(2), n=2, m=3, n_theta=2, x_dim=4, feature_dim=6,
                                       hidden=(8,), e_std=np.linspace(0.5, 2.0, 6))
    c = ck.TrainCheckpointer(tmp_path, {"train_config": {}})
    c.save(5, state, [{"step": 5, "loss": 1.5}], basis, np.array([1.0, 2.0]), np.array([0.25, -3.0]))
    template = jax.tree.map(jnp.zeros_like, state)
    restored, history = ck.TrainCheckpointer(tmp_path, {"train_config": {}}).restore(template)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert history == [{"step": 5, "loss": 1.5}]
    loaded, info = ck.load_basis(tmp_path)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(basis)):
        np.testing.assert_array_equal(a, b)
    assert loaded.shape == (2, 3, 2) and loaded.hidden == (8,)
    np.testing.assert_array_equal(info["theta_converged"], np.array([0.25, -3.0], np.float32))


class _World:
    feature_dim = 384


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's aborted reads
def test_load_errors_name_both_values(tmp_path):
    basis = ml.networks.init_mlp_basis(jax.random.key(2), n=2, m=2, n_theta=4, x_dim=2, feature_dim=40,
                                       hidden=(8, 8))
    c = ck.TrainCheckpointer(tmp_path / "c", {"train_config": {}})
    c.save(1, {"a": jnp.zeros(2)}, [], basis, np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="feature_dim = 40 but the world, law or arguments ask for feature_dim = 384"):
        ck.load_basis(tmp_path / "c", world=_World())
    with pytest.raises(ValueError, match="m = 2 but the world, law or arguments ask for m = 3"):
        ck.load_basis(tmp_path / "c", m=3)
    from magic_jax.laws import tracked_velocity_law
    with pytest.raises(ValueError, match="n = 2 but the world, law or arguments ask for n = 3"):
        ck.load_basis(tmp_path / "c", law=tracked_velocity_law(-jnp.eye(3), jnp.eye(3)[:, :2], 1.0))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ck.load_basis(tmp_path / "missing")
    os.makedirs(tmp_path / "empty")
    with pytest.raises(ValueError, match="no sidecar.json"):
        ck.load_basis(tmp_path / "empty")
    # corrupt sidecar
    shutil.copytree(tmp_path / "c", tmp_path / "bad_json")
    (tmp_path / "bad_json" / "sidecar.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        ck.load_basis(tmp_path / "bad_json")
    # sidecar claiming other shapes than the stored arrays
    shutil.copytree(tmp_path / "c", tmp_path / "lying")
    side = json.loads((tmp_path / "lying" / "sidecar.json").read_text())
    side["architecture"]["hidden"] = [9, 8]
    (tmp_path / "lying" / "sidecar.json").write_text(json.dumps(side))
    with pytest.raises(ValueError, match="could not be read|do not match"):
        ck.load_basis(tmp_path / "lying")
    # damaged arrays
    shutil.copytree(tmp_path / "c", tmp_path / "damaged")
    for root, _, files in os.walk(tmp_path / "damaged" / "1" / "model"):
        for f in files:
            os.remove(os.path.join(root, f))
    with pytest.raises(ValueError, match="could not be read"):
        ck.load_basis(tmp_path / "damaged")


def test_resume_refuses_other_config_or_data(log, tmp_path):
    cfg = config(steps=10, checkpoint_every=10)
    ml.train(cfg, log, None, ck.TrainCheckpointer(tmp_path, run_info(cfg, log)))
    longer = cfg.replace(steps=20)                   # steps may change on resume
    other = cfg.replace(learning_rate=1e-2)
    with pytest.raises(ValueError, match="learning_rate: checkpoint 0.001 vs now 0.01"):
        ml.train(other, log, None, ck.TrainCheckpointer(tmp_path, run_info(other, log)))
    info = run_info(cfg, log)
    info["data"]["sha256"] = "0" * 64
    with pytest.raises(ValueError, match="trained on data"):
        ml.train(cfg, log, None, ck.TrainCheckpointer(tmp_path, info))
    res = ml.train(longer, log, None, ck.TrainCheckpointer(tmp_path, run_info(longer, log)))
    assert [h["step"] for h in res.history] == [0, 10, 20]
