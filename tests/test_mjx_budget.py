"""`experiments.mjx_budget`: the accounting behind make eval-mjx's floor (closed loops, log steps, CLI times) and
MuJoCo C's measured rate, on synthetic summaries and a tiny model (no MJX world is built)."""
import json
import math
import os
import time

import mujoco
import numpy as np
import pytest

from experiments import mjx_budget

LOG = """== sysid_mjx
== sysid_mjx: 41.9 s, of which compiling 38.7 s (187 XLA compiles, 0 from the compilation cache)
== mjx_slopes (40 seeds)
  slopes  pd  37.0 s  position_rmse median 0.2
== mjx_slopes: 940.6 s, of which compiling 309.4 s (200 XLA compiles)
== done in 982.5 s
"""


def test_cli_times_reads_only_the_end_lines():
    assert mjx_budget.cli_times(LOG) == {"sysid_mjx": (41.9, 38.7), "mjx_slopes": (940.6, 309.4)}


def test_closed_loops_counts_every_row_of_every_run_and_the_speed_sweep():
    summary = {"n_seeds": 40, "scenarios": {
        "degraded": {"controllers": {"pd": {}, "constant_phi": {}, "dnn_phi": {}}, "fault": True},
        "nominal": {"controllers": {"pd": {}, "dnn_phi": {}}},
        "speed_sweep": {"seeds": [0, 1, 2], "e_perp_rms_by_speed": {"1": {"pd": {}, "dnn_phi": {}}, "2.5": {"pd": {}}}},
        "notes": {"paper": "no controllers here"}}}
    assert mjx_budget.closed_loops(summary) == 5 * 40 + 3 * 3


def test_log_control_steps_per_experiment():
    # the slopes' drives run at TRAIN_DT (0.05 s) whatever the evaluation's period
    slopes = {"data": {"num_drives": 4, "drive_s": 300.0}, "eval": {"dt": 0.1}}
    car = {"collect_trajectories": 12, "collect_steps": 3000, "dt": 0.05}
    assert mjx_budget.log_control_steps("mjx_slopes", slopes) == (4 * 6000, 0.05)
    assert mjx_budget.log_control_steps("mjx_ackermann", car) == (36000, 0.05)
    assert mjx_budget.log_control_steps("mjx_degradation", {}) == (0, 0.0)   # it drives the slopes' basis


BOX = """<mujoco><option timestep="0.005"/><worldbody><geom type="plane" size="5 5 .1"/>
<body pos="0 0 .2"><freejoint/><geom type="box" size=".1 .1 .1"/></body></worldbody></mujoco>"""


def test_c_rate_is_a_positive_rate_on_a_tiny_model():
    m = mujoco.MjModel.from_xml_string(BOX)
    d = mujoco.MjData(m)
    rate = mjx_budget.c_rate(m, d, np.zeros(0), batch=2, steps=20, repeats=1)
    assert math.isfinite(rate) and rate > 0


def test_budget_refuses_a_missing_or_empty_results_folder(tmp_path):
    with pytest.raises(ValueError, match="not a directory"):
        mjx_budget.budget(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="no eval-mjx summary"):
        mjx_budget.budget(str(tmp_path))


def test_budget_takes_an_experiment_without_a_summary_from_the_log(tmp_path):
    b = mjx_budget.budget(str(tmp_path), LOG.split("== mjx_slopes (40")[0])
    assert [r["experiment"] for r in b["rows"]] == ["sysid_mjx"]
    assert b["total"]["wall_s"] == pytest.approx(41.9) and b["total"]["floor_s"] == 0.0
    assert "| sysid_mjx | 41.9 | 38.7 |" in mjx_budget.markdown(b)


def test_cli_usage_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        mjx_budget.main(["--results", str(tmp_path), "--rate-batch", "0"])
    assert e.value.code == 2 and "--rate-batch must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        mjx_budget.main(["--results", str(tmp_path / "nope")])
    assert e.value.code == 2 and "is not a directory" in capsys.readouterr().err
    (tmp_path / "log").write_text(LOG)
    mjx_budget.main(["--results", str(tmp_path), "--log", str(tmp_path / "log"), "--json"])
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["experiment"] for r in rows] == ["sysid_mjx", "mjx_slopes"]


def _write(path, obj, mtime=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    if mtime is not None:
        os.utime(path, (mtime, mtime))


def test_budget_counts_steps_and_this_runs_training(tmp_path, monkeypatch):
    """physics steps = loops x n_steps x substeps + log drives x their substeps, the floor = training + steps / rate;
    a train summary older than the run (a reused checkpoint) is no training of this run."""
    box = mujoco.MjModel.from_xml_string(BOX)               # timestep 5 ms: 10 substeps at 0.05 s, 20 at 0.1 s
    monkeypatch.setattr(mjx_budget, "_model", lambda name, c: (box, 20, mujoco.MjData(box), np.zeros(0)))
    monkeypatch.setattr(mjx_budget, "c_rate", lambda *a, **k: 1.0e5)
    now = time.time()
    slopes = {"n_seeds": 2, "wall_s": 100.0, "compile": {"total_s": 30.0},
              "scenarios": {"slopes": {"controllers": {"pd": {}, "dnn_phi": {}, "oracle_phi": {}}}},
              "config": {"n_steps": 50, "eval": {"dt": 0.1}, "data": {"num_drives": 2, "drive_s": 10.0}}}
    _write(tmp_path / "mjx_slopes" / "summary.json", slopes, now)
    _write(tmp_path / "mjx_slopes" / "train" / "summary.json", {"wall_s_this_run": 42.0}, now - 50.0)
    degradation = {"n_seeds": 2, "wall_s": 10.0, "scenarios": {"degraded": {"controllers": {"pd": {}}}},
                   "config": {"n_steps": 30, "eval": {"dt": 0.1}}}
    _write(tmp_path / "mjx_degradation" / "summary.json", degradation, now)
    _write(tmp_path / "mjx_degradation" / "train" / "summary.json", {"wall_s_this_run": 99.0}, now - 1000.0)
    b = mjx_budget.budget(str(tmp_path))
    rows = {r["experiment"]: r for r in b["rows"]}
    # 3 rows x 2 seeds x 50 steps x 20 substeps, and 2 drives x 200 steps at 0.05 s x 10 substeps
    assert rows["mjx_slopes"]["physics_steps"] == 3 * 2 * 50 * 20 + 2 * 200 * 10
    assert rows["mjx_slopes"]["training_s"] == 42.0            # written during the run
    assert rows["mjx_degradation"]["training_s"] is None       # written 1000 s before a 10 s run began
    assert rows["mjx_degradation"]["physics_steps"] == 1 * 2 * 30 * 20
    assert b["total"]["floor_s"] == pytest.approx(42.0 + (10000 + 1200) / 1.0e5)
    assert rows["mjx_slopes"]["wall_s"] == 100.0 and rows["mjx_slopes"]["compile_s"] == 30.0


def test_budget_names_an_unreadable_summary_and_an_unfinished_experiment(tmp_path, monkeypatch, capsys):
    box = mujoco.MjModel.from_xml_string(BOX)
    monkeypatch.setattr(mjx_budget, "_model", lambda name, c: (box, 10, mujoco.MjData(box), np.zeros(0)))
    monkeypatch.setattr(mjx_budget, "c_rate", lambda *a, **k: 1.0e5)
    _write(tmp_path / "mjx_slopes" / "summary.json", {"n_seeds": 2, "scenarios": {}})
    with pytest.raises(ValueError, match="not a summary this tool can read"):
        mjx_budget.budget(str(tmp_path))
    (tmp_path / "mjx_slopes" / "summary.json").unlink()
    log = LOG + "== mjx_degradation (40 seeds)\n== mjx_degradation: 5.0 s, of which compiling 1.0 s\n"
    b = mjx_budget.budget(str(tmp_path), log)
    assert "No summary for mjx_slopes, mjx_degradation" in mjx_budget.markdown(b)
    with pytest.raises(SystemExit) as e:
        mjx_budget.main(["--results", str(tmp_path), "--log", str(tmp_path / "missing.log")])
    assert e.value.code == 2 and "is not a file" in capsys.readouterr().err
