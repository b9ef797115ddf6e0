"""`experiments.sweep` (``make sweep``): specs, points, bad input before any work, and a whole small sweep on a toy
target (the analytic tracked world of tests.helpers) with its summary, report and figures."""
import dataclasses
import json
import os
import types

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli
from experiments import sweep as sw
from experiments.config import Config
from magic_jax.rollout import trajectory_metrics
from tests.helpers import velocity_reference_fn, world_and_controller

DT = 0.05


@dataclasses.dataclass(frozen=True)
class ToyGains(Config):
    R: float = 1.0
    Q: float = 0.01


@dataclasses.dataclass(frozen=True)
class ToyConfig(Config):
    gains: ToyGains = ToyGains()
    eta: float = 0.7
    duration_s: float = 4.0


def _toy_target(config, scenario, names, cache):
    if scenario != "toy":
        raise ValueError(f"unknown scenario {scenario!r}")
    world, wp, _ = world_and_controller(eta=config.eta, dt=DT)
    _, _, pd = world_and_controller(eta=config.eta, dt=DT, R=config.gains.R, Q=config.gains.Q, adapt=False)
    _, _, cphi = world_and_controller(eta=config.eta, dt=DT, R=config.gains.R, Q=config.gains.Q)
    n = int(round(config.duration_s / DT))
    ctrl = {"pd": pd, "constant_phi": cphi, "dnn_phi": cphi}
    cache.setdefault("builds", 0)
    cache["builds"] += 1
    return world, wp, {k: ctrl[k] for k in names}, velocity_reference_fn(n, DT), n, \
        lambda traj: trajectory_metrics(traj, DT), None


@pytest.fixture
def toy(monkeypatch):
    module = types.SimpleNamespace(default_config=ToyConfig, sweep_target=_toy_target)
    monkeypatch.setitem(cli.EXPERIMENTS, "toy", types.SimpleNamespace(load=lambda: module))
    monkeypatch.setitem(sw.TARGETS, "toy", ("toy", "cumulative_error"))
    return sw.SweepConfig(target="toy", axes={"gains.Q": [0.01, 1.0], "gains.R": [0.1, 1.0, 10.0]})


def test_grid_and_random_points():
    cfg = sw.SweepConfig(axes={"a": [1, 2], "b": [3, 4, 5]})
    pts = sw.points(cfg)
    assert pts[:3] == [{"a": 1, "b": 3}, {"a": 1, "b": 4}, {"a": 1, "b": 5}] and len(pts) == 6
    rnd = sw.points(cfg.replace(mode="random", n_random=50))
    assert len(rnd) == 50 and all(1 <= p["a"] <= 2 and 3 <= p["b"] <= 5 for p in rnd)
    assert rnd == sw.points(cfg.replace(mode="random", n_random=50))


@pytest.mark.parametrize("change, match", [
    (dict(target="nope"), "target must be one of"),
    (dict(axes={}), "axes is empty"),
    (dict(axes={"gains.Q": []}), "non-empty list"),
    (dict(axes={"gains.Q": [0.1, float("nan")]}), "finite"),
    (dict(axes={"gains.Q": [-1.0, 1.0]}), "gains must be >= 0"),
    (dict(mode="random"), "n_random"),
    (dict(mode="random", n_random=4, axes={"gains.Q": [0.1]}), "range"),
    (dict(memory_budget_mb=0.0), "memory_budget_mb"),
    (dict(chunk_points=-5), "chunk_points"),
])
def test_bad_sweep_specs_fail_with_one_line(change, match):
    with pytest.raises(ValueError, match=match):
        sw.validate_config(sw.SweepConfig().replace(**change))


def test_the_cli_rejects_a_bad_spec_before_any_work():
    with pytest.raises(SystemExit, match="axes is empty"):
        cli.main(["sweep", "--seeds", "2", "--set", "axes={}"])
    with pytest.raises(SystemExit, match="gains must be >= 0"):
        cli.main(["sweep", "--seeds", "2", "--set", 'axes={"gains.R": [-1]}'])


def test_unknown_leaf_and_loop_changing_values_fail_before_any_run(toy, tmp_path):
    with pytest.raises(ValueError, match="no entry 'nope'"):
        sw.run([0, 1], toy.replace(axes={"gains.nope": [1.0]}), out_dir=str(tmp_path), verbose=False)
    with pytest.raises(ValueError, match="cannot be swept in one compiled loop"):
        sw.run([0, 1], toy.replace(axes={"duration_s": [2.0, 3.0]}), out_dir=str(tmp_path), verbose=False)
    assert not (tmp_path / "summary.json").exists()


def test_a_whole_toy_sweep_writes_summary_report_and_heatmaps_and_resumes(toy, tmp_path):
    out = str(tmp_path / "toy")
    s = sw.run([0, 1, 2], toy.replace(chunk_points=2), out_dir=out, verbose=False)
    assert s["experiment"] == "sweep" and s["n_seeds"] == 3 and s["sweep"]["n_points"] == 6
    for f in ("summary.json", "report.md", "heatmaps.png"):
        assert os.path.exists(os.path.join(out, f)), f
    with open(os.path.join(out, "summary.json")) as f:
        on_disk = json.load(f)
    entry = on_disk["scenarios"]["point_0003"]
    assert entry["point"] == {"gains.Q": 1.0, "gains.R": 0.1}
    assert set(entry["controllers"]) == {"constant_phi", "dnn_phi", "pd"}
    assert entry["cumulative_error_reduction_pct_dnn_vs_constant"] == pytest.approx(0.0)   # dnn_phi is cphi here
    # PD ignores the adaptation gains: its median is the same at every point
    pd = [e["controllers"]["pd"]["cumulative_error"]["median"] for e in on_disk["scenarios"].values()]
    assert np.allclose(pd, pd[0])
    cphi = [e["controllers"]["constant_phi"]["cumulative_error"]["median"] for e in on_disk["scenarios"].values()]
    assert not np.allclose(cphi, cphi[0])
    report = open(os.path.join(out, "report.md")).read()
    assert "R/Q" in report and "Best point per controller" in report
    # rerun: every chunk is on disk, nothing recomputes, same numbers
    again = sw.run([0, 1, 2], toy.replace(chunk_points=2), out_dir=out, verbose=False)
    assert all(t["chunks_computed"] == 0 for t in again["sweep"]["throughput"]["by_controller"].values())
    assert again["scenarios"] == s["scenarios"]
    # one axis: a line plot
    sw.run([0, 1], toy.replace(axes={"eta": [0.5, 0.9]}, controllers=("pd",)), out_dir=str(tmp_path / "line"),
           verbose=False)
    assert os.path.exists(tmp_path / "line" / "lines.png")


def test_sweep_targets_exist_for_every_listed_experiment():
    for name in sw.TARGETS:
        assert hasattr(cli.EXPERIMENTS[name].load(), "sweep_target"), name
    _ = jnp.zeros(())
