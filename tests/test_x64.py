"""Float64 end to end: with jax_enable_x64 the closed loop and training run in float64 and agree with float32.

x64 must be set before JAX creates its first array, so the float64 run is a subprocess (JAX_ENABLE_X64=1)
running the same ``run_case`` as the float32 run in this process. Both runs get the same inputs: a deterministic
velocity reference, a start at the origin (only the heading is drawn, and on a uniform terrain it does not touch
the velocity loop, so poses are not compared) and one driving log written by the float32 run.
"""
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

pytestmark = pytest.mark.slow  # two processes, each compiling four closed loops and two training steps (~65 s)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N_STEPS, DT = 80, 0.05
CONTROLLERS = {"full": {}, "diagonal": dict(law="diagonal"),
               "euler_plus": dict(discretisation="euler", gamma_sign=1, gamma_max=1.0, eta=0.6),
               "filtered": dict(lpf_alpha=0.5, u_min=-1.0, u_max=1.0, eta=0.7)}
VELOCITY_FIELDS = ("v", "u", "s", "theta", "Gamma", "y")


def sinusoid_reference(key):
    """The same v_ref for every key: v_x = 0.5 + 0.3 sin(0.7 t), omega = 0.4 sin(1.1 t), in the default float."""
    import jax.numpy as jnp

    from magic_jax.reference import VelocityReference

    del key
    t = np.arange(N_STEPS) * DT
    v = np.stack([0.5 + 0.3 * np.sin(0.7 * t), 0.4 * np.sin(1.1 * t)], -1)
    v_dot = np.stack([0.21 * np.cos(0.7 * t), 0.44 * np.cos(1.1 * t)], -1)
    f = jnp.result_type(float)
    return VelocityReference(v=jnp.asarray(v, f), v_dot=jnp.asarray(v_dot, f))


def run_case(path, log_path):
    """Closed loops of every controller above and three training steps of each formulation; saved to ``path``.

    The driving log is read from ``log_path``, or made (synthetic, float32) and written there if it is missing.
    """
    import jax.numpy as jnp

    from magic_jax import dataset, meta_learning as ml
    from magic_jax.rollout import run_monte_carlo, trajectory_metrics
    from tests.helpers import world_and_controller

    out = {}
    for name, kw in CONTROLLERS.items():
        world, wp, cp = world_and_controller(**kw)
        wp = wp.replace(start_box=jnp.zeros(4))
        out[f"{name}/params_dtypes"] = np.array(sorted({str(a.dtype) for a in jax.tree.leaves(cp)
                                                        if jnp.issubdtype(a.dtype, jnp.floating)}))
        traj = run_monte_carlo(world, wp, cp, sinusoid_reference, jax.random.split(jax.random.key(1), 2), N_STEPS)
        out[f"{name}/pose_dtype"] = np.array(str(traj.pose.dtype))
        for field in VELOCITY_FIELDS:
            out[f"{name}/{field}"] = np.asarray(getattr(traj, field))
        out[f"{name}/velocity_rmse"] = np.asarray(trajectory_metrics(traj, DT)["velocity_rmse"])
    if not os.path.exists(log_path):
        log, _, _ = dataset.synthetic_log(jax.random.key(3), num_trajectories=2, num_steps=800, feature_dim=3)
        dataset.save_log(log_path, log)
    log, _ = dataset.load_log(log_path)
    for form in ("prefix", "direct"):
        cfg = ml.TrainConfig(steps=3, hidden=(8, 8), window_min_s=1.2, window_max_s=2.0, chunk_s=6.0,
                             chunks_per_step=2, batch_windows=8, val_windows=8, log_every=1, eval_every=1,
                             checkpoint_every=1, formulation=form)
        result = ml.train(cfg, log)
        for i, leaf in enumerate(jax.tree.leaves(result.basis.params)):
            out[f"train_{form}/param{i}"] = np.asarray(leaf)
        out[f"train_{form}/loss"] = np.array([h["loss"] for h in result.history[1:]], np.dtype(jnp.result_type(float)))
        out[f"train_{form}/val_loss"] = np.array([h["val_loss"] for h in result.history],
                                                 np.dtype(jnp.result_type(float)))
        out[f"train_{form}/theta_converged"] = np.asarray(result.theta_converged)
    np.savez(path, **out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("x64")
    f32, f64, log = tmp / "f32.npz", tmp / "f64.npz", str(tmp / "log.npz")
    assert not jax.config.jax_enable_x64  # this process is the float32 run
    run_case(str(f32), log)
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    code = ("import jax; jax.config.update('jax_default_matmul_precision', 'highest'); "
            f"from tests.test_x64 import run_case; run_case({str(f64)!r}, {log!r})")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return np.load(f32), np.load(f64)


def test_x64_closed_loop_and_training_run_in_float64(runs):
    """Every gain of the controller, every logged value and the trained weights are float64 under x64 (float32
    without it)."""
    f32, f64 = runs
    for name in CONTROLLERS:
        assert f32[f"{name}/params_dtypes"].tolist() == ["float32"]
        assert f64[f"{name}/params_dtypes"].tolist() == ["float64"]
        assert (str(f32[f"{name}/pose_dtype"]), str(f64[f"{name}/pose_dtype"])) == ("float32", "float64")
    for key in f32.files:
        if "dtype" in key:
            continue
        assert f32[key].dtype == np.float32, key
        assert f64[key].dtype == np.float64, key
        assert np.isfinite(f64[key]).all(), key


def test_x64_closed_loop_agrees_with_float32(runs):
    """80 steps (4 s) of each controller on the same inputs: float32 and float64 differ by float32 rounding.

    Error / scale, scale = the field's largest value (y: its rounding scale max|v| / dt, since y is a finite
    difference of v): measured at most 2e-5 (theta, whose scale is small), 1e-6 elsewhere; bound 1e-4.
    """
    f32, f64 = runs
    for name in CONTROLLERS:
        v_scale = np.abs(f64[f"{name}/v"]).max()
        for field in VELOCITY_FIELDS + ("velocity_rmse",):
            a, b = f32[f"{name}/{field}"].astype(np.float64), f64[f"{name}/{field}"]
            scale = v_scale / DT if field == "y" else np.abs(b).max()
            err = np.abs(a - b).max() / scale
            assert err < 1e-4, (name, field, err)
            assert err > 0, (name, field)  # the float64 run really computed in float64


def test_x64_training_agrees_with_float32(runs):
    """Three Adam steps from the same initial weights on the same windows: weights, losses and the converged theta
    agree to 1e-4 of each array's scale (measured: at most 7e-6, the biases; 1e-6 elsewhere)."""
    f32, f64 = runs
    keys = [k for k in f32.files if k.startswith("train_")]
    assert len(keys) == 2 * (6 + 3)  # 3 layers x (kernel, bias), loss, val_loss, theta_converged per formulation
    for key in keys:
        a, b = f32[key].astype(np.float64), f64[key]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * np.abs(b).max(), err_msg=key)
        assert np.abs(a - b).max() > 0, key
