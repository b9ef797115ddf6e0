"""`make train` (python -m experiments.train): flags, outputs, and kill-then-rerun resumption."""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from experiments import train as train_cli
from magic_jax import checkpoint as ck, dataset

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_set_overrides_and_bad_flags():
    from experiments.cli import apply_overrides, main

    cfg = train_cli.default_config().to_dict()
    out = apply_overrides(cfg, ["train.hidden=[8,8]", "train.formulation=direct", "train.chunk_s=null",
                                "train.learning_rate=0.01"])["train"]
    assert out["hidden"] == [8, 8] and out["formulation"] == "direct" and out["chunk_s"] is None
    assert out["learning_rate"] == 0.01 and cfg["train"]["learning_rate"] == 1e-3  # the default is not modified
    with pytest.raises(SystemExit, match="has no entry 'bogus'"):
        main(["train", "--set", "train.bogus=1"])
    with pytest.raises(SystemExit, match="steps must be a positive integer"):
        main(["train", "--set", "train.steps=0"])
    with pytest.raises(SystemExit, match="formulation must be one of"):
        main(["train", "--set", "train.formulation=fast"])


def test_default_config_is_the_papers():
    cfg = train_cli.default_config().to_dict()
    t = cfg["train"]
    assert (t["learning_rate"], t["theta_r"], t["window_min_s"], t["window_max_s"], t["lambda_r"],
            t["batch_windows"], t["n_theta"], t["hidden"]) == (1e-3, 1.0, 1.2, 30.0, 0.1, 70, 4, [200, 200])
    assert cfg["collector"]["num_trajectories"] == 1 and cfg["collector"]["num_steps"] == 150_000
    assert cfg["world"]["dt"] == 0.05 and t["formulation"] == "prefix"


def test_training_curve_png(tmp_path):
    history = [{"step": 0, "val_loss": 5.0}, {"step": 10, "loss": 3.0}, {"step": 20, "loss": 1.0, "val_loss": 1.5}]
    path = tmp_path / "r" / "training_curve.png"
    train_cli.plot_training_curve(history, str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p for p in os.listdir(tmp_path / "r") if p.startswith(".tmp")] == []


def _command(data, out, results, steps):
    sets = {"hidden": "[16,16]", "window_max_s": "3.0", "chunk_s": "6.0", "chunks_per_step": "2",
            "batch_windows": "16", "val_windows": "32", "log_every": "10", "eval_every": "100",
            "checkpoint_every": "10"}
    cmd = [sys.executable, "-m", "experiments", "train", "--set", f"data={data}", "--set", f"out={out}",
           "--set", f"results={results}", "--set", f"train.steps={steps}", "--set", "train.seed=3"]
    for k, v in sets.items():
        cmd += ["--set", f"train.{k}={v}"]
    return cmd


@pytest.mark.slow
def test_kill_and_rerun_resumes_to_the_uninterrupted_result(tmp_path):
    log, how, _ = dataset.synthetic_log(jax.random.key(0), num_trajectories=2, num_steps=1000, feature_dim=3)
    data = tmp_path / "log.npz"
    dataset.save_log(data, log, {"kind": "synthetic", **how})
    steps = 400
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    # interrupted: SIGKILL once a few checkpoints exist, then rerun the same command
    out_a, res_a = tmp_path / "ckpt_a", tmp_path / "res_a"
    proc = subprocess.Popen(_command(data, out_a, res_a, steps), cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 240
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        try:
            killed_at = ck.read_sidecar(out_a)["latest_step"]
        except (FileNotFoundError, ValueError):
            killed_at = None
        if killed_at is not None and killed_at >= 50:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stdout.read().decode()[-3000:]
    assert killed_at is not None and killed_at < steps
    rerun = subprocess.run(_command(data, out_a, res_a, steps), cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    assert "resuming from" in rerun.stdout
    first_step = int(rerun.stdout.split("step ")[1].split("/")[0].strip())
    assert first_step > 0  # the rerun's first progress line is past 0: it continued

    # uninterrupted
    out_b, res_b = tmp_path / "ckpt_b", tmp_path / "res_b"
    straight = subprocess.run(_command(data, out_b, res_b, steps), cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=300)
    assert straight.returncode == 0, straight.stdout[-3000:] + straight.stderr[-3000:]

    a, info_a = ck.load_basis(out_a, n=2, m=2, feature_dim=3)
    b, info_b = ck.load_basis(out_b, n=2, m=2, feature_dim=3)
    assert info_a["step"] == info_b["step"] == steps
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(info_a["theta_converged"], info_b["theta_converged"])

    summary = json.loads((res_a / "summary.json").read_text())
    assert summary["final_val_loss"] < summary["initial_val_loss"]
    assert (res_a / "training_curve.png").read_bytes()[:4] == b"\x89PNG"
    steps_logged = [h["step"] for h in summary["history"]]
    assert steps_logged == sorted(set(steps_logged)) and steps_logged[-1] == steps


def test_train_collects_the_car_log_by_vehicle_name(tmp_path):
    """``--set vehicle=ackermann``: the log is the car's lateral subsystem (x = (v_y, omega), u = delta)."""
    cfg = train_cli.default_config().replace(vehicle="ackermann", data=str(tmp_path / "car.npz"))
    cfg = cfg.replace(collector=cfg.collector.replace(num_steps=400))
    train_cli.make_log(cfg, cfg.data, print_fn=lambda *a: None)
    log, meta = dataset.load_log(cfg.data)
    assert log.x.shape == (1, 400, 2) and log.u.shape == (1, 400, 1) and log.y.shape == (1, 400, 2)
    assert meta["made_by"]["model"] == "LateralLaw" and np.abs(log.u).max() <= 0.25 + 1e-6
