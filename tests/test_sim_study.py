"""End-to-end simulation study at small scale: train a small Phi, run the three scenarios, check the outputs."""
import json
import os

import pytest

from experiments import sim_study
from experiments import train as train_exp

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim")
    tcfg = train_exp.default_config()
    tcfg = tcfg.replace(data=str(tmp / "log.npz"), out=str(tmp / "ckpt"), results=str(tmp / "train"),
                        collector=tcfg.collector.replace(num_steps=12000),
                        train=tcfg.train.replace(steps=150, hidden=(64, 64), window_max_s=10.0, chunk_s=20.0,
                                                 chunks_per_step=4, log_every=50, eval_every=150,
                                                 checkpoint_every=150, val_windows=64))
    train_exp.run(tcfg, print_fn=lambda *a: None)
    cfg = sim_study.default_config().replace(checkpoint=tcfg.out, duration_s=30.0)
    out = str(tmp / "results")
    summary = sim_study.run(list(range(6)), cfg, out_dir=out, figures=True, verbose=False)
    return summary, out


def test_summary_json_has_the_common_shape(small_study):
    summary, out = small_study
    with open(os.path.join(out, "summary.json")) as f:
        on_disk = json.load(f)
    assert on_disk["experiment"] == "sim_study" and on_disk["n_seeds"] == 6 and on_disk["seeds"] == list(range(6))
    for key in ("device", "versions", "config"):
        assert key in on_disk
    assert set(on_disk["scenarios"]) == {"in_distribution", "night", "adversarial"}
    for scenario in on_disk["scenarios"].values():
        for name in ("constant_phi", "dnn_phi", "dnn_phi_no_adapt", "pd"):
            for metric in ("cumulative_error", "position_rmse"):
                assert set(scenario["controllers"][name][metric]) == {"median", "p25", "p75", "mean", "std", "n"}
                assert scenario["controllers"][name][metric]["n"] == 6
            assert scenario["controllers"][name]["n_finite"] == 6 and scenario["controllers"][name]["diverged_seeds"] == []
    report = open(os.path.join(out, "report.md")).read()
    assert "90.1%" in report and "in_distribution" in report
    for scenario in ("in_distribution", "night", "adversarial"):
        assert os.path.getsize(os.path.join(out, f"{scenario}.png")) > 10_000


def test_trained_dnn_beats_constant_phi_in_distribution(small_study):
    summary, _ = small_study
    c = summary["scenarios"]["in_distribution"]["controllers"]
    assert c["dnn_phi"]["cumulative_error"]["median"] < c["constant_phi"]["cumulative_error"]["median"]
    # and adaptation helps both over the PD baseline
    assert c["constant_phi"]["cumulative_error"]["median"] < c["pd"]["cumulative_error"]["median"]
