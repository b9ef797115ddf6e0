"""`experiments.mjx_budget`: the accounting behind make eval-mjx's floor (closed loops, log steps, CLI times) and
MuJoCo C's measured rate, on synthetic summaries and a tiny model (no MJX world is built)."""
import json
import math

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
    slopes = {"data": {"num_drives": 4, "drive_s": 300.0}, "eval": {"dt": 0.05}}
    car = {"collect_trajectories": 12, "collect_steps": 3000}
    assert mjx_budget.log_control_steps("mjx_slopes", slopes) == 4 * 6000
    assert mjx_budget.log_control_steps("mjx_ackermann", car) == 36000
    assert mjx_budget.log_control_steps("mjx_degradation", {}) == 0   # it drives the slopes' basis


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
