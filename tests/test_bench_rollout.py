"""The closed-loop benchmark compares the same computation: its NumPy loops equal the JAX loop step for step."""
import jax
import numpy as np
import pytest

from experiments.bench_rollout import Problem, numpy_closed_loop
from magic_jax.metrics import cumulative_error
from magic_jax.rollout import monte_carlo


@pytest.mark.parametrize("phi,form", [("constant", "as run"), ("dnn", "as run"), ("dnn", "gpu small ops"),
                                      ("dnn_table", "gpu small ops")])
def test_numpy_loop_equals_jax_loop_step_for_step(phi, form, monkeypatch):
    """u, v and theta of every step and the cumulative error agree to float32 tolerance on 3 seeds x 30 steps; also
    with the loop as MAGIC_JAX_SMALL_OPS=1 runs it on a GPU (controller and world straight-line code)."""
    if form == "gpu small ops":
        from magic_jax import rollout, small_ops

        monkeypatch.setattr(small_ops, "STRAIGHT_LINE", True)
        monkeypatch.setattr(rollout, "SMALL_OPS", "1")
        monkeypatch.setattr(rollout, "step_control", rollout.fast_control)
    problem = Problem(phi, steps=30)
    keys = problem.keys(3)
    traj = jax.jit(lambda wp, cp, k: monte_carlo(problem.world, wp, cp, problem.make_reference, k, problem.steps))(
        problem.wp, problem.cp, keys)
    ref = numpy_closed_loop(problem.numpy_inputs(3), record=True)
    for name in ("u", "v", "theta"):
        got = np.swapaxes(np.asarray(getattr(traj, name)), 0, 1)
        scale = np.abs(got).max()
        np.testing.assert_allclose(ref[name], got, rtol=0, atol=1e-5 * scale, err_msg=name)
    np.testing.assert_allclose(ref["cumulative_error"], cumulative_error(traj.v, traj.v_ref, problem.world.dt),
                               rtol=1e-5)
    # the run exercises the loop: theta adapts, and for the DNN Phi differs between seeds (features under each)
    assert np.abs(np.asarray(traj.theta[:, -1] - traj.theta[:, 0])).max() > 1e-3
    if phi != "constant":
        assert np.asarray(traj.phi[:, 0]).std(axis=0).max() > 1e-3
