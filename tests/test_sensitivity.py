"""experiments.sensitivity's analysis: the paper's point, the region reaching the headline, its cost."""
from experiments import gains
from experiments.sensitivity import SensitivityConfig, analyse, report_markdown


def row(dt, Q, R, const, dnn):
    return {"dt": dt, "Q": Q, "R": R, "R_over_Q": R / Q, "constant_phi": const, "dnn_phi": dnn,
            "reduction_pct": 100.0 * (const - dnn) / const}


def test_analysis_marks_the_paper_point_and_the_region_reaching_the_headline():
    cfg = SensitivityConfig()
    rows = [row(0.05, 1.0, 0.1, 1.0, 0.5), row(0.05, 0.01, 1.0, 4.0, 0.3), row(0.1, 1.0, 0.1, 1.2, 0.7)]
    an = analyse(rows, gains.table("sim"), cfg)
    assert [r["paper_point"] for r in rows] == [True, False, False]
    assert an["paper_point"] is rows[0]
    assert an["points_reaching_headline"] == [rows[1]]          # 92.5 % >= 90.1 %
    assert rows[1]["constant_phi_vs_paper_point"] == 4.0        # what the region costs the baseline
    summary = {"n_seeds": 3, "config": dict(cfg.to_dict(), paper_gains=gains.table("sim").to_dict()),
               "scenarios": {"points": {"rows": rows, "analysis": an}}}
    text = report_markdown(summary)
    assert "| 0.05 * | 1 | 0.1 |" in text and "4.0x its error at the paper's point" in text


def test_analysis_without_a_point_reaching_the_headline_names_the_best():
    cfg = SensitivityConfig()
    rows = [row(0.05, 1.0, 0.1, 1.0, 0.5), row(0.05, 0.1, 1.0, 1.0, 0.4)]
    an = analyse(rows, gains.table("sim"), cfg)
    assert an["points_reaching_headline"] == [] and an["best"] is rows[1]
    summary = {"n_seeds": 3, "config": dict(cfg.to_dict(), paper_gains=gains.table("sim").to_dict()),
               "scenarios": {"points": {"rows": rows, "analysis": an}}}
    assert "No point reaches" in report_markdown(summary)


def test_reductions_with_ceiling_and_seed_text():
    import numpy as np

    from experiments.harness import reductions_with_ceiling, seed_text

    rng = np.random.default_rng(0)
    base = 1.0 + rng.random(40)
    per_seed = {"constant_phi": base, "dnn_phi": 0.6 * base, "oracle_phi": 0.5 * base}
    red = reductions_with_ceiling(per_seed, "constant_phi", "oracle_phi")
    assert set(red) == {"dnn_phi", "oracle_phi"}
    np.testing.assert_allclose(red["dnn_phi"]["median"]["value"], 40.0)
    np.testing.assert_allclose(red["oracle_phi"]["mean"]["share_of_ceiling"], 1.0)
    np.testing.assert_allclose(red["dnn_phi"]["mean"]["share_of_ceiling"], 0.8)
    lo, hi = red["dnn_phi"]["median"]["ci95"]
    assert lo <= 40.0 + 1e-9 and hi >= 40.0 - 1e-9     # a constant ratio: the interval collapses onto the value
    assert seed_text(range(40)) == "seeds 0-39" and seed_text([3, 5]) == "seeds 3,5"


def test_the_slopes_target_takes_its_gain_table_headline_period_path_and_an_own_results_folder():
    from experiments.sensitivity import AXES, TARGETS, default_out, resolved

    cfg = resolved(SensitivityConfig(target="mjx_slopes"))
    slopes = gains.table("slopes")
    assert cfg.scenario == "slopes" and cfg.headline_pct == 53.0 and TARGETS["mjx_slopes"][4] == "eval.dt"
    assert slopes.Q in cfg.qr_axes["gains.Q"] and slopes.R in cfg.qr_axes["gains.R"]   # the grid holds the paper's point
    assert cfg.period_axes == AXES["mjx_slopes"][1]
    assert default_out("mjx_slopes") != default_out("sim_study")
    an = analyse([row(0.05, slopes.Q, slopes.R, 0.1, 0.06), row(0.05, 1.0, 0.5, 0.2, 0.08)], slopes, cfg)
    assert an["paper_point"]["R"] == slopes.R and len(an["points_reaching_headline"]) == 1   # 60 % >= 53 %
    import pytest
    with pytest.raises(ValueError, match="target must be one of"):
        resolved(SensitivityConfig(target="nope"))
