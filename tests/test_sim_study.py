"""End-to-end simulation study at small scale: train a small Phi, run the three scenarios, check the outputs."""
import json
import os

import numpy as np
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
    # the paper's rows, one never-worse row and the ceiling (each new controller is a compile; the suite's budget)
    cfg = sim_study.default_config().replace(checkpoint=tcfg.out, duration_s=30.0,
                                             controllers=("constant_phi", "dnn_phi", "dnn_phi_no_adapt",
                                                          "dnn_phi_fixed_converged", "pd", "dnn_phi_aug_proj"),
                                             oracles=("oracle_phi",))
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


def test_the_summary_has_reductions_with_intervals_and_the_ceiling(small_study):
    summary, out = small_study
    red = summary["scenarios"]["in_distribution"]["reductions_vs_constant"]
    assert set(red) == {"dnn_phi", "dnn_phi_no_adapt", "dnn_phi_fixed_converged", "pd", "dnn_phi_aug_proj",
                        "oracle_phi"}
    for r in red.values():
        lo, hi = r["median"]["ci95"]
        assert lo <= hi and np.isfinite(r["median"]["value"])
    top = red["oracle_phi"]["median"]
    assert top["share_of_ceiling"] == (1.0 if top["value"] > 0 else None)
    with open(os.path.join(out, "report.md")) as f:
        text = f.read()
    assert "seeds 0-5" in text and "oracle_phi" in text and "dnn_phi_aug_proj" in text


def test_trained_dnn_beats_constant_phi_in_distribution(small_study):
    summary, _ = small_study
    c = summary["scenarios"]["in_distribution"]["controllers"]
    assert c["dnn_phi"]["cumulative_error"]["median"] < c["constant_phi"]["cumulative_error"]["median"]
    # and adaptation helps both over the PD baseline
    assert c["constant_phi"]["cumulative_error"]["median"] < c["pd"]["cumulative_error"]["median"]
