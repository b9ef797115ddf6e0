"""`make train` (python -m experiments.train): flags and outputs. Kill-then-rerun resumption is
tests/test_faults.py's (tests/kill_train.py)."""
import os
import sys

import numpy as np
import pytest

from experiments import train as train_cli
from magic_jax import dataset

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


def test_train_collects_the_car_log_by_vehicle_name(tmp_path):
    """``--set vehicle=ackermann``: the log is the car's lateral subsystem (x = (v_y, omega), u = delta)."""
    cfg = train_cli.default_config().replace(vehicle="ackermann", data=str(tmp_path / "car.npz"))
    cfg = cfg.replace(collector=cfg.collector.replace(num_steps=400))
    train_cli.make_log(cfg, cfg.data, print_fn=lambda *a: None)
    log, meta = dataset.load_log(cfg.data)
    assert log.x.shape == (1, 400, 2) and log.u.shape == (1, 400, 1) and log.y.shape == (1, 400, 2)
    assert meta["made_by"]["model"] == "LateralLaw" and np.abs(log.u).max() <= 0.25 + 1e-6
