"""experiments.sensitivity's targets beyond the sim study and the slopes: the analytic Ackermann car (the paper gives
no number: no headline) and the MJX track degradation (the headline is against PD, not constant Phi), and the
degradation's sweep target (`experiments.mjx_degradation.sweep_target`) built with the system identification and
the basis stubbed."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import gains, harness, sensitivity
from experiments.sensitivity import (
    SensitivityConfig,
    analyse,
    report_markdown,
    resolved,
)
from magic_jax.rollout import seed_world_and_reference


def _decade_either_side(axis, value):
    return value in axis and np.isclose(min(axis), value / 10) and np.isclose(max(axis), value * 10)


@pytest.mark.parametrize("target, experiment, table", [("ackermann", "ackermann", "ackermann"),
                                                       ("mjx_degradation", "mjx_degradation", "slopes")])
def test_a_target_resolves_to_its_experiments_scenario_metric_gains_and_control_period(target, experiment, table):
    import importlib

    from experiments import sweep
    from experiments.cli import configure

    module = importlib.import_module(f"experiments.{experiment}")
    cfg = resolved(SensitivityConfig(target=target))
    t = sensitivity.TARGETS[target]
    # the sweep runs this target's default scenario and metric
    assert (cfg.scenario, t.metric) == sweep.TARGETS[target]
    # the gain table is the one the experiment runs with, and both grids hold it with a decade either side
    paper = gains.table(table)
    assert module.default_config().gains == paper
    assert _decade_either_side(cfg.qr_axes["gains.Q"], paper.Q) and _decade_either_side(cfg.qr_axes["gains.R"], paper.R)
    assert _decade_either_side(cfg.period_axes["gains.R"], paper.R) and 0.05 in cfg.periods
    # the control period's path is a real entry of the experiment's config, at the paper's 20 Hz by default
    node = module.default_config().to_dict()
    for part in t.dt_path.split("."):
        node = node[part]
    assert node == cfg.paper_dt == 0.05
    assert configure(module.default_config(), [f"{t.dt_path}=0.1"]).to_dict() != module.default_config().to_dict()
    assert sensitivity.default_out(target) == f"results/sensitivity_{target}"


def test_the_car_has_no_headline_and_the_degradation_is_held_against_pd():
    from experiments import ackermann, mjx_degradation

    car = resolved(SensitivityConfig(target="ackermann"))
    assert car.headline_pct is None and car.baseline == "constant_phi"
    assert car.controllers == ("constant_phi", "dnn_phi") and sensitivity.TARGETS["ackermann"].claim == ackermann.PAPER_CLAIM
    deg = resolved(SensitivityConfig(target="mjx_degradation"))
    assert deg.baseline == "pd" and deg.controllers == ("pd", "dnn_phi") and deg.scenario == "degraded"
    assert deg.headline_pct == mjx_degradation.PAPER_IMPROVEMENT_PCT["dnn_phi"] == 31.0
    # the baseline is a config field; extra controllers are kept; the others keep theirs
    assert resolved(SensitivityConfig(target="sim_study")).controllers == ("constant_phi", "dnn_phi")
    both = resolved(SensitivityConfig(target="mjx_degradation", controllers=("pd", "constant_phi", "dnn_phi")))
    assert both.baseline == "pd" and both.controllers == ("pd", "constant_phi", "dnn_phi")
    assert resolved(SensitivityConfig(target="mjx_degradation", baseline="constant_phi")).controllers == (
        "constant_phi", "dnn_phi")
    # an explicit headline, or none, overrides the target's
    assert resolved(SensitivityConfig(target="ackermann", headline_pct=50.0)).headline_pct == 50.0
    assert resolved(SensitivityConfig(target="mjx_slopes", headline_pct=None)).headline_pct is None


def test_bad_targets_baselines_and_controllers_fail_with_one_clear_error():
    with pytest.raises(ValueError, match=r"target must be one of \['sim_study', 'mjx_slopes', 'ackermann', "
                                         r"'mjx_degradation'\], got 'degredation'"):
        resolved(SensitivityConfig(target="degredation"))
    with pytest.raises(ValueError, match="target must be one of"):
        sensitivity.run([0], {"target": "nope"}, out_dir="/nonexistent/never_written")   # before any work
    with pytest.raises(ValueError, match=r"must include the baseline 'pd' and 'dnn_phi' \(missing \['pd'\]\)"):
        resolved(SensitivityConfig(target="mjx_degradation", controllers=("constant_phi", "dnn_phi")))
    with pytest.raises(ValueError, match="baseline must be another controller than dnn_phi"):
        resolved(SensitivityConfig(baseline="dnn_phi"))


def _sweep_summary(metric, points_medians):
    """A sweep's summary.json shape (`experiments.sweep.make_summary`): per point its overrides and, per controller,
    the metric's statistics, with the mean set apart from the median (the reduction must read the medians)."""
    scenarios = {}
    for i, (point, medians) in enumerate(points_medians):
        scenarios[f"point_{i:04d}"] = {
            "point": point, "controllers": {c: {metric: {"median": m, "mean": 3.0 * m}} for c, m in medians.items()},
            f"{metric}_reduction_pct_dnn_vs_constant": harness.reduction_pct(medians["constant_phi"],
                                                                            medians["dnn_phi"])}
    return {"scenarios": scenarios}


def _summary(cfg, rows, table):
    cfg = resolved(cfg)
    an = analyse(rows, gains.table(table), cfg)
    metric = sensitivity.TARGETS[cfg.target].metric
    return {"n_seeds": 4, "seeds": [0, 1, 2, 3],
            "config": dict(cfg.to_dict(), paper_gains=gains.table(table).to_dict(), metric=metric, gain_table=table),
            "scenarios": {"points": {"rows": rows, "analysis": an}}}


def test_the_degradation_reduction_is_against_pds_median_and_the_report_names_pd(tmp_path):
    slopes = gains.table("slopes")
    s = _sweep_summary("position_rmse", [
        ({"gains.Q": slopes.Q, "gains.R": slopes.R}, {"pd": 0.10, "constant_phi": 0.08, "dnn_phi": 0.075}),
        ({"gains.Q": 1.0, "gains.R": 0.5}, {"pd": 0.10, "constant_phi": 0.30, "dnn_phi": 0.06})])
    rows = sensitivity._points(s, 0.05, slopes, "position_rmse", baseline="pd")
    assert [r["reduction_pct"] for r in rows] == pytest.approx([25.0, 40.0])          # (pd - dnn) / pd of the medians
    assert rows[1]["constant_phi"] == 0.30 and rows[0]["baseline"] == "pd"           # every controller's median
    vs_constant = sensitivity._points(s, 0.05, slopes, "position_rmse")
    assert vs_constant[1]["reduction_pct"] == pytest.approx(80.0)                    # the default stays constant Phi
    cfg = SensitivityConfig(target="mjx_degradation", controllers=("pd", "constant_phi", "dnn_phi"))
    summary = _summary(cfg, rows, "slopes")
    an = summary["scenarios"]["points"]["analysis"]
    assert an["baseline"] == "pd" and an["paper_point"] is rows[0]
    assert an["points_reaching_headline"] == [rows[1]]                               # 40 % >= 31 %, 25 % < 31 %
    assert rows[1]["pd_vs_paper_point"] == pytest.approx(1.0) and "constant_phi_vs_paper_point" not in rows[1]
    text = report_markdown(summary)
    assert "DNN Phi vs PD, reduction of the median position rmse" in text
    assert "| dt [s] | Q | R | R/Q | PD | DNN Phi | constant Phi | reduction [%] | PD / paper point |" in text
    assert "At the paper's point the reduction is 25.0 % (paper: 31.0 %)" in text
    assert "reached at: dt 0.05 s, Q 1, R 0.5 (R/Q 0.5; PD 0.1" in text              # each point by its Q and R
    # PD's error is the same at both points: the region is DNN Phi's own, not a worse baseline
    assert "PD's error is within 5 % of its error at the paper's point (PD does not adapt" in text
    assert "partly because the baseline is worse" not in text
    rows[1]["pd"] = 0.2                                    # a baseline worse there: the other reading
    rows[1]["pd_vs_paper_point"] = 2.0
    assert "partly because the baseline is worse" in report_markdown(summary)
    rows[1]["pd"], rows[1]["pd_vs_paper_point"] = 0.10, 1.0
    assert "--set target=mjx_degradation" in text and "tab:control_coeffs_slopes" in text
    with open(tmp_path / "summary.json", "w") as f:
        json.dump(summary, f)
    digest = harness.sensitivity_digest(str(tmp_path / "summary.json"))
    assert digest["text"].startswith("at the paper's point (DNN Phi vs PD) 25.0 %;")
    assert "PD's median error is 0.1" in digest["text"]
    sensitivity.figure(rows, cfg, str(tmp_path / "reduction.png"))
    assert (tmp_path / "reduction.png").stat().st_size > 0


def test_without_a_headline_the_report_gives_the_paper_point_and_the_best_and_no_headline(tmp_path):
    from experiments import ackermann

    car = gains.table("ackermann")
    s = _sweep_summary("e_perp_rms", [
        ({"gains.Q": car.Q, "gains.R": car.R}, {"constant_phi": 0.20, "dnn_phi": 0.15}),
        ({"gains.Q": 10.0, "gains.R": car.R}, {"constant_phi": 0.40, "dnn_phi": 0.10}),
        ({"gains.Q": 0.1, "gains.R": car.R}, {"constant_phi": 0.10, "dnn_phi": 0.12})])
    rows = sensitivity._points(s, 0.05, car, "e_perp_rms")
    summary = _summary(SensitivityConfig(target="ackermann"), rows, "ackermann")
    an = summary["scenarios"]["points"]["analysis"]
    assert an["headline_pct"] is None and an["points_reaching_headline"] == [] and an["best"] is rows[1]
    text = report_markdown(summary)
    assert f"The paper gives no number for this experiment (its claim: {ackermann.PAPER_CLAIM})" in text
    assert "At the paper's point the reduction is 25.0 % (constant Phi 0.2, DNN Phi 0.15)." in text
    assert ("The largest reduction is 75.0 % at dt 0.05 s, R/Q 0.001 (constant Phi 0.4, 2.0x its error at the "
            "paper's point; DNN Phi 0.1).") in text
    assert "paper: " not in text and "reached at" not in text and "No point reaches" not in text
    assert "tab:control_coeffs_ackermann" in text and "--set target=ackermann" in text
    # the car's report quotes it through the same digest and links the folder sensitivity_ackermann
    (tmp_path / "sensitivity_ackermann").mkdir()
    with open(tmp_path / "sensitivity_ackermann" / "summary.json", "w") as f:
        json.dump(summary, f)
    report = {}
    harness.attach_sensitivity(report, str(tmp_path / "ackermann"), "sensitivity_ackermann")
    assert report["sensitivity"]["text"] == ("at the paper's point 25.0 %; the paper gives no number to hold it "
                                             "against; the largest is 75.0 % at dt 0.05 s, R/Q 0.001.")
    lines = "\n".join(harness.sensitivity_lines(report, "sensitivity_ackermann", "make sensitivity-car"))
    assert "[../sensitivity_ackermann/report.md](../sensitivity_ackermann/report.md)" in lines
    assert "From its summary.json (4 seeds)" in lines
    sensitivity.figure(rows, SensitivityConfig(target="ackermann"), str(tmp_path / "reduction.png"))
    assert (tmp_path / "reduction.png").stat().st_size > 0


# --- the degradation's sweep target, with the sysid and the basis stubbed --------------------------------------

A_STUB, B_STUB = -2.0 * jnp.eye(2), 2.0 * jnp.eye(2)


@pytest.fixture
def stubbed(monkeypatch):
    """mjx_degradation without the system identification and the trained basis: B_n = 2 I, and the slopes basis
    replaced by the constant basis with theta_0 = 0.1 (so dnn_phi is a controller of its own)."""
    from experiments import mjx_common
    from magic_jax.basis import constant_phi

    info = {"theta_converged": [0.1, 0.0, 0.0, 0.1], "theta_r": [1.0] * 4, "step": 0}
    monkeypatch.setattr(mjx_common, "nominal_model", lambda d: (A_STUB, B_STUB, None))
    monkeypatch.setattr(mjx_common, "slopes_basis", lambda c, print_fn=print: (constant_phi(), info))


def _build(axes, scenario="degraded", controllers=("pd", "dnn_phi"), fixed=None):
    from experiments import sweep

    cfg = sweep.SweepConfig(target="mjx_degradation", scenario=scenario, axes=axes, controllers=controllers,
                            fixed=fixed or {})
    sweep.validate_config(cfg)
    return sweep.build_points(cfg, scenario, sweep.points(cfg))


def test_the_degradation_sweep_target_builds_the_faulted_figure8_with_per_point_gains(stubbed):
    from experiments import mjx_degradation
    from magic_jax.sweep import stack_points

    world, wps, cps, make_ref, n_steps, _metric_fn, randomize, _base = _build({"gains.R": [0.5, 5.0]})
    assert world.dt == 0.05 and n_steps == 1200                 # two 30 s laps at 20 Hz
    assert len(wps) == 2 and float(wps[0].degradation.enabled) == 1.0
    assert float(wps[0].degradation.factor) == pytest.approx(0.7) and float(wps[0].degradation.period) == 3.0
    assert "fault_factor_range" in randomize.draws              # the run's per-seed fault randomisation
    # the point's params differ in no leaf (only the controllers' R)
    _, batched = stack_points(wps, "world params")
    assert not any(jax.tree.leaves(batched))
    assert [float(np.asarray(c.adaptation.R).reshape(-1)[0]) for c in cps["pd"]] == [0.5, 5.0]
    # the start: the figure 8's centre along its first heading, as in `run`
    ref, start, n = mjx_degradation.figure8_reference(mjx_degradation.default_config(), 0.05)
    np.testing.assert_allclose(np.asarray(wps[0].init_pose), start)
    assert n == n_steps
    for a, b in zip(jax.tree.leaves(make_ref(jax.random.key(0))), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # without the fault, and the control period and the fault's own leaves
    _, wps_n, *_ = _build({"gains.R": [5.0]}, scenario="nominal")
    assert float(wps_n[0].degradation.enabled) == 0.0
    w2, _, _, _, n2, *_ = _build({"gains.R": [5.0]}, fixed={"eval.dt": 0.1})
    assert w2.dt == 0.1 and n2 == 600
    _, wps_f, *_ = _build({"degradation.factor": [0.3, 0.7]}, controllers=("pd",))
    assert [round(float(w.degradation.factor), 6) for w in wps_f] == [0.3, 0.7]


def test_the_degradation_sweep_target_refuses_what_it_cannot_run(stubbed):
    with pytest.raises(ValueError, match=r"unknown scenario 'faulted' for mjx_degradation; expected one of "
                                         r"\['degraded', 'nominal', 'degraded_box_limits'\]"):
        _build({"gains.R": [5.0]}, scenario="faulted")
    with pytest.raises(ValueError, match="the ceiling needs dB fitted from the PD runs"):
        _build({"gains.R": [5.0]}, controllers=("pd", "oracle_phi"))
    with pytest.raises(ValueError, match="needs box_u_limits"):
        _build({"gains.R": [5.0]}, scenario="degraded_box_limits", fixed={"box_u_limits": None})


class _Captured(Exception):
    pass


def test_a_degradation_sweep_point_runs_what_the_experiment_runs(stubbed, monkeypatch, tmp_path):
    """At the paper's point the sweep target hands the closed loop what `mjx_degradation.run` hands it for its
    faulted run: the same world, world params, controller params per controller, reference, randomiser and run
    length (a sweep point is then that run alone, tests/test_sweep.py). No closed loop is compiled: ``run`` is
    stopped at its first evaluation. docs/sweep.md gives both runs' per-seed numbers with the trained basis."""
    from experiments import mjx_degradation

    captured = {}

    def capture(world, params, controllers, make_ref, seeds, n_steps, *, randomize=None, label="", **kw):
        captured.update(world=world, params=params, controllers=controllers, make_ref=make_ref, n_steps=n_steps,
                        randomize=randomize, label=label)
        raise _Captured

    monkeypatch.setattr(harness, "evaluate", capture)
    with pytest.raises(_Captured):
        mjx_degradation.run([0, 1], mjx_degradation.default_config().replace(controllers=()),
                            out_dir=str(tmp_path), figures_on=False, verbose=False)
    assert captured["label"] == "degraded"
    world, wps, cps, make_ref, n_steps, _, randomize, _ = _build({"gains.R": [gains.table("slopes").R]},
                                                                 controllers=mjx_degradation.CONTROLLERS)
    assert n_steps == captured["n_steps"]
    assert world.dt == captured["world"].dt and world.substeps == captured["world"].substeps

    def same(a, b, what):
        la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
        assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb), what
        for x, y in zip(la, lb):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=what)

    # each seed's world and reference as the rollout draws them (the sweep writes the per-step noise levels into
    # the params, the run's randomiser copies them from its ranges: the seeded params agree, the ranges do not)
    for key in harness.seed_keys([0, 7]):
        wp_s, ref_s = seed_world_and_reference(wps[0], make_ref, key, randomize)
        wp_r, ref_r = seed_world_and_reference(captured["params"], captured["make_ref"], key, captured["randomize"])
        same(wp_s.replace(randomization=None), wp_r.replace(randomization=None), "seeded world params")
        same(ref_s, ref_r, "seeded reference")
        assert float(wp_s.degradation.factor) != pytest.approx(0.7)        # the fault's factor is drawn per seed
        assert float(np.asarray(wp_s.pose_noise_std).max()) > 0             # and the noise levels are on
    assert set(captured["controllers"]) == set(mjx_degradation.CONTROLLERS)
    for name in mjx_degradation.CONTROLLERS:
        same(cps[name][0], captured["controllers"][name], name)
    # and the check can fail: another point's controllers differ from the run's
    *_, cps_other, _, _, _, _, _ = _build({"gains.R": [0.5]}, controllers=("pd",))
    with pytest.raises(AssertionError):
        same(cps_other["pd"][0], captured["controllers"]["pd"], "pd at R 0.5")
