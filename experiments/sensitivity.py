"""Sensitivity of an experiment's headline reduction: DNN Phi vs its baseline (constant Phi; PD for the track
degradation) as a function of R/Q and of the control period, with the paper's gains marked (a number with its
region, not a single number).

Two sweeps of `experiments.sweep` on the target (``target``, `TARGETS`: the simulation study, the MJX slopes, the
analytic Ackermann car, the MJX track degradation; same seeds, same checkpoint, the paper's scenario):

* R/Q: the grid ``qr_axes`` of Q x R at the paper's control period;
* control period: for each dt of ``periods`` (a fixed override: the world's period, so the run length in steps
  changes; one compiled loop per period), the R axis ``period_axes`` at the paper's Q.

The report (``results/sensitivity/report.md``, or ``results/sensitivity_<target>/`` for the other targets, from
its summary.json) tabulates every point's median metric of the baseline and DNN Phi and the reduction, marks the
paper's point (its gain table, dt 0.05 s), states in which region the paper's headline reduction is reached (sim
study: 90.1 % of the cumulative error vs constant Phi; slopes: 53 % of the position RMSE vs constant Phi; track
degradation: 31 % of the position RMSE vs PD, `tab:tracking_error_fault`; the paper states the last two of the
mean, here of the median) and what the baseline's absolute error is there against the paper's point. Where the
paper gives no number (the Ackermann car: `experiments.ackermann.PAPER_CLAIM`) the report says so and gives the
paper's point and the best point, with no headline. The default scenario and gains stay the paper's; nothing is
tuned.

    python -m experiments sensitivity [--seeds 40] [--set periods=[0.025,0.05]] [--out results/sensitivity]
    python -m experiments sensitivity --set target=mjx_slopes --out results/sensitivity_mjx_slopes
    python -m experiments sensitivity --set target=ackermann          # results/sensitivity_ackermann
    python -m experiments sensitivity --set target=mjx_degradation    # results/sensitivity_mjx_degradation (vs PD)
"""
from __future__ import annotations

import dataclasses
import os
import sys
from typing import NamedTuple

import numpy as np

from experiments import ackermann, sim_study
from experiments.config import Config
from experiments.harness import controller_label, reduction_pct
from magic_jax.report import atomic_write_text, summary_dict, write_summary


class Target(NamedTuple):
    """What the sensitivity of one experiment holds fixed: its scenario and metric (`experiments.sweep.TARGETS`),
    its gain table (`experiments.gains`), the paper's headline reduction [%] (None where the paper gives no number;
    ``claim`` then says what it claims instead), the config path of the control period, and the baseline the
    headline is against."""

    scenario: str
    metric: str
    gain_table: str
    headline_pct: float | None
    dt_path: str
    baseline: str = "constant_phi"
    claim: str = ""


TARGETS = {"sim_study": Target("in_distribution", "cumulative_error", "sim", sim_study.PAPER_REDUCTION_PCT, "world.dt"),
           "mjx_slopes": Target("slopes", "position_rmse", "slopes", 53.0, "eval.dt"),  # mjx_slopes.PAPER_IMPROVEMENT_PCT
           # sec:experiments_traxxas gives no number (fig:trajectories_traxxas only)
           "ackermann": Target("circle", "e_perp_rms", "ackermann", None, "dt", claim=ackermann.PAPER_CLAIM),
           # tab:tracking_error_fault: DNN Phi 31 % better than nonlinear PD (mjx_degradation.PAPER_IMPROVEMENT_PCT)
           "mjx_degradation": Target("degraded", "position_rmse", "slopes", 31.0, "eval.dt", baseline="pd")}


# per target: the Q x R grid and the R axis of the period sweep, each holding the paper's gains with a decade either
# side (the car: Q 1, R 0.01 of tab:control_coeffs_ackermann; the degradation: tab:control_coeffs_slopes, as its run)
AXES = {"sim_study": ({"gains.Q": [0.001, 0.01, 0.1, 1.0], "gains.R": [0.1, 1.0, 10.0]}, {"gains.R": [0.1, 1.0, 10.0]}),
        "mjx_slopes": ({"gains.Q": [0.01, 0.1, 1.0], "gains.R": [0.5, 5.0, 50.0]}, {"gains.R": [0.5, 5.0, 50.0]}),
        "ackermann": ({"gains.Q": [0.1, 1.0, 10.0], "gains.R": [0.001, 0.01, 0.1]}, {"gains.R": [0.001, 0.01, 0.1]}),
        "mjx_degradation": ({"gains.Q": [0.01, 0.1, 1.0], "gains.R": [0.5, 5.0, 50.0]},
                            {"gains.R": [0.5, 5.0, 50.0]})}

GAIN_TABLE_LABELS = {"sim": "tab:control_coeffs_sim", "slopes": "tab:control_coeffs_slopes",
                     "ackermann": "tab:control_coeffs_ackermann"}


@dataclasses.dataclass(frozen=True)
class SensitivityConfig(Config):
    target: str = "sim_study"          # TARGETS; the fields below left at their defaults follow the target
    scenario: str = ""                 # "" = the target's
    qr_axes: dict = dataclasses.field(default_factory=dict)      # {} = the target's (AXES)
    periods: tuple = (0.025, 0.05, 0.1)
    period_axes: dict = dataclasses.field(default_factory=dict)  # {} = the target's (AXES)
    baseline: str = ""                 # the controller the reduction is against; "" = the target's (constant_phi, pd)
    controllers: tuple = ()            # () = (baseline, "dnn_phi"); others given here are run and tabulated too
    headline_pct: float | None = -1.0  # < 0: the target's headline (TARGETS); None: the paper gives no number
    paper_dt: float = 0.05
    fixed: dict = dataclasses.field(default_factory=dict)   # overrides of the target at every point (e.g. duration_s)


def default_config() -> SensitivityConfig:
    return SensitivityConfig()


def resolved(config: SensitivityConfig) -> SensitivityConfig:
    """``config`` with the target's scenario, headline, axes, baseline and controllers where they are left at their
    defaults. ValueError for an unknown target, or controllers that leave out the baseline or DNN Phi."""
    if config.target not in TARGETS:
        raise ValueError(f"target must be one of {list(TARGETS)}, got {config.target!r}")
    t = TARGETS[config.target]
    qr, per = AXES[config.target]
    baseline = config.baseline or t.baseline
    if baseline == "dnn_phi":
        raise ValueError("baseline must be another controller than dnn_phi (the reduction is DNN Phi's against it)")
    controllers = tuple(config.controllers) or (baseline, "dnn_phi")
    missing = [n for n in (baseline, "dnn_phi") if n not in controllers]
    if missing:
        raise ValueError(f"controllers {list(controllers)} must include the baseline {baseline!r} and 'dnn_phi' "
                         f"(missing {missing})")
    headline = config.headline_pct
    return config.replace(scenario=config.scenario or t.scenario, baseline=baseline, controllers=controllers,
                          headline_pct=t.headline_pct if headline is not None and headline < 0 else headline,
                          qr_axes=dict(config.qr_axes) or qr, period_axes=dict(config.period_axes) or per)


def _points(summary: dict, dt: float, paper, metric: str = "cumulative_error",
            baseline: str = "constant_phi") -> list[dict]:
    """One row per sweep point: dt, Q, R (the paper's where the sweep does not vary them), the median ``metric`` of
    every controller of the sweep (keyed by name), the baseline's name, and DNN Phi's reduction of the median against
    the baseline's (`experiments.harness.reduction_pct`)."""
    rows = []
    for entry in summary["scenarios"].values():
        p, c = entry["point"], entry["controllers"]
        q, r = float(p.get("gains.Q", paper.Q)), float(p.get("gains.R", paper.R))
        medians = {name: c[name][metric]["median"] for name in c}
        rows.append({"dt": dt, "Q": q, "R": r, "R_over_Q": r / q if q > 0 else float("inf"), **medians,
                     "baseline": baseline, "reduction_pct": reduction_pct(medians[baseline], medians["dnn_phi"])})
    return rows


def analyse(rows: list[dict], paper, config: SensitivityConfig) -> dict:
    """Marks the paper's point in ``rows`` (in place, with every row's errors relative to it) and returns where the
    headline reduction is reached, the paper's point and the best point."""
    config = resolved(config)
    base = config.baseline
    for r in rows:
        r["paper_point"] = bool(np.isclose(r["Q"], paper.Q) and np.isclose(r["R"], paper.R)
                                and np.isclose(r["dt"], config.paper_dt))
    ref = next((r for r in rows if r["paper_point"]), None)
    if ref is not None:
        for r in rows:
            r[f"{base}_vs_paper_point"] = r[base] / ref[base]
            r["dnn_phi_vs_paper_point"] = r["dnn_phi"] / ref["dnn_phi"]
    headline = config.headline_pct
    return {"paper_point": ref, "headline_pct": headline, "baseline": base,
            "claim": "" if headline is not None else TARGETS[config.target].claim,
            "points_reaching_headline": [] if headline is None else [r for r in rows if r["reduction_pct"] >= headline],
            "best": max(rows, key=lambda r: r["reduction_pct"])}


DEFAULT_OUT = "results/sensitivity"


def default_out(target: str) -> str:
    """Where a target's sensitivity goes unless ``--out`` says otherwise (the reports link these folders)."""
    return DEFAULT_OUT if target == "sim_study" else f"{DEFAULT_OUT}_{target}"


def report_command(target: str) -> str:
    """The command that makes a target's sensitivity (the reports quote it)."""
    return "python -m experiments sensitivity" + ("" if target == "sim_study" else f" --set target={target}")


def run(seeds, config=None, out_dir=None, figures=True, verbose=True) -> dict:
    from experiments import gains as paper_gains
    from experiments import sweep

    config = resolved(SensitivityConfig.coerce(config))
    t = TARGETS[config.target]
    metric, table, dt_path = t.metric, t.gain_table, t.dt_path
    if out_dir is None:
        from magic_jax.report import check_writable

        out_dir = default_out(config.target)
        check_writable(out_dir, "--out")
    if not config.periods:
        raise ValueError("periods must hold at least one control period")
    if any(not float(dt) > 0 for dt in config.periods):
        raise ValueError(f"periods must be > 0 s, got {list(config.periods)}")
    paper = paper_gains.table(table)
    common = {"target": config.target, "scenario": config.scenario, "controllers": tuple(config.controllers),
              "metric": metric}
    sweeps = {"qr": sweep.run(seeds, sweep.SweepConfig(**common, axes=dict(config.qr_axes), fixed=dict(config.fixed),
                                                       name="sensitivity-qr"),
                              out_dir=os.path.join(out_dir, "qr"), figures=figures, verbose=verbose)}
    rows = _points(sweeps["qr"], config.paper_dt, paper, metric, config.baseline)
    for dt in config.periods:
        if abs(float(dt) - config.paper_dt) < 1e-12 and set(config.period_axes) <= set(config.qr_axes):
            continue   # the R/Q grid already holds these points
        s = sweep.run(seeds, sweep.SweepConfig(**common, axes=dict(config.period_axes),
                                               fixed={**config.fixed, dt_path: float(dt)},
                                               name=f"sensitivity-dt{dt:g}"),
                      out_dir=os.path.join(out_dir, f"dt_{dt:g}"), figures=figures, verbose=verbose)
        sweeps[f"dt_{dt:g}"] = s
        rows += _points(s, float(dt), paper, metric, config.baseline)
    analysis = analyse(rows, paper, config)
    summary = summary_dict("sensitivity", seeds, dict(config.to_dict(), paper_gains=paper.to_dict(), metric=metric,
                                                      gain_table=table),
                           {"points": {"rows": rows, "analysis": analysis}})
    write_summary(out_dir, summary)
    if figures:
        figure(rows, config, os.path.join(out_dir, "reduction.png"))
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    if verbose:
        print(report_markdown(summary))
    return summary


def figure(rows, config, path):
    """The reduction against R/Q per control period (the paper's point starred, its headline dotted where it gives
    one), and both controllers' median errors."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.harness import save_figure

    config = resolved(config)
    base, base_label = config.baseline, controller_label(config.baseline)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.8))
    for dt in sorted({r["dt"] for r in rows}):
        sel = sorted((r for r in rows if r["dt"] == dt), key=lambda r: r["R_over_Q"])
        x = [r["R_over_Q"] for r in sel]
        ax0.plot(x, [r["reduction_pct"] for r in sel], "o-", label=f"dt {dt:g} s")
        ax1.plot(x, [r[base] for r in sel], "o-", label=f"{base_label}, dt {dt:g} s")
        ax1.plot(x, [r["dnn_phi"] for r in sel], "x--", label=f"DNN Phi, dt {dt:g} s")
    for r in rows:
        if r["paper_point"]:
            ax0.plot(r["R_over_Q"], r["reduction_pct"], "k*", ms=14, label="paper's gains")
            ax1.plot(r["R_over_Q"], r[base], "k*", ms=14)
    if config.headline_pct is not None:
        ax0.axhline(config.headline_pct, color="k", ls=":", lw=1.0)
        ax0.text(ax0.get_xlim()[0], config.headline_pct, " paper's headline", va="bottom", fontsize=8)
    else:
        ax0.set_title("the paper gives no number for this experiment", fontsize=8)
    for ax in (ax0, ax1):
        ax.set_xscale("log")
        ax.set_xlabel("R / Q")
        ax.grid(alpha=0.3)
    ax1.set_yscale("log")
    metric = TARGETS[config.target].metric.replace("_", " ")
    ax0.set_ylabel(f"DNN Phi vs {base_label}: reduction of the median {metric} [%]", fontsize=8)
    ax1.set_ylabel(f"median {metric}")
    ax0.legend(fontsize=7)
    ax1.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)


def report_markdown(summary: dict) -> str:
    """The sensitivity's report: every point's medians and reduction against the baseline, the paper's point, where
    the paper's headline is reached (or, where the paper gives no number, that it gives none and the best point)."""
    cfg = summary["config"]
    body = summary["scenarios"]["points"]
    rows, an = body["rows"], body["analysis"]
    target = cfg.get("target", "sim_study")
    base = cfg.get("baseline") or "constant_phi"
    bl = controller_label(base)
    metric = cfg.get("metric", "cumulative_error").replace("_", " ")
    table = GAIN_TABLE_LABELS[cfg.get("gain_table", "sim")]
    others = [n for n in cfg.get("controllers", ()) if n not in (base, "dnn_phi")]
    lines = [f"# Sensitivity of the {target.replace('_', ' ')} reduction ({cfg['scenario']})", "",
             (f"{summary['n_seeds']} seeds per point; DNN Phi vs {bl}, reduction of the median {metric}. "
              f"The paper's point: Q {cfg['paper_gains']['Q']}, R {cfg['paper_gains']['R']} "
              f"({table}), dt {cfg['paper_dt']} s (marked *). Made by `{report_command(target)}`; every point is a "
              "sweep point of `make sweep` (qr/, dt_*/ beside this report)."), "",
             f"| dt [s] | Q | R | R/Q | {bl} | DNN Phi | "
             + "".join(f"{controller_label(n)} | " for n in others)
             + f"reduction [%] | {bl} / paper point |",
             "|---|---|---|---|---|---|---|---|" + "---|" * len(others)]
    for r in sorted(rows, key=lambda r: (r["dt"], r["R_over_Q"], r["Q"])):
        mark = " *" if r["paper_point"] else ""
        rel = r.get(f"{base}_vs_paper_point")
        lines.append(f"| {r['dt']:g}{mark} | {r['Q']:g} | {r['R']:g} | {r['R_over_Q']:.3g} | {r[base]:.4g} | "
                     f"{r['dnn_phi']:.4g} | " + "".join(f"{r[n]:.4g} | " for n in others)
                     + f"{r['reduction_pct']:.1f} | {'-' if rel is None else f'{rel:.2f}x'} |")
    lines.append("")
    ref, reached, b = an["paper_point"], an["points_reaching_headline"], an["best"]
    if an["headline_pct"] is None:
        lines.append(f"The paper gives no number for this experiment (its claim: {an.get('claim') or 'none stated'}), "
                     "so no headline is held against these points.")
        if ref is not None:
            lines.append(f"At the paper's point the reduction is {ref['reduction_pct']:.1f} % ({bl} "
                         f"{ref[base]:.3g}, DNN Phi {ref['dnn_phi']:.3g}).")
        lines.append(f"The largest reduction is {b['reduction_pct']:.1f} % at dt {b['dt']:g} s, R/Q "
                     f"{b['R_over_Q']:.3g} ({bl} {b[base]:.3g}"
                     + (f", {b[f'{base}_vs_paper_point']:.1f}x its error at the paper's point" if ref else "")
                     + f"; DNN Phi {b['dnn_phi']:.3g}).")
        lines += ["", "![reduction](reduction.png)", ""]
        return "\n".join(lines)
    if ref is not None:
        lines.append(f"At the paper's point the reduction is {ref['reduction_pct']:.1f} % (paper: "
                     f"{an['headline_pct']} %).")
    if reached:
        parts = [f"dt {r['dt']:g} s, Q {r['Q']:g}, R {r['R']:g} (R/Q {r['R_over_Q']:.3g}; {bl} {r[base]:.3g}"
                 + (f", {r[f'{base}_vs_paper_point']:.1f}x its error at the paper's point" if ref else "")
                 + f"; DNN Phi {r['dnn_phi']:.3g})" for r in reached]
        ratios = [r.get(f"{base}_vs_paper_point") for r in reached]
        if ref is not None and all(x is not None and abs(x - 1.0) <= 0.05 for x in ratios):
            why = (f" There {bl}'s error is within 5 % of its error at the paper's point"
                   + (" (PD does not adapt: Q and R do not change it)" if base == "pd" else "")
                   + ", so the reduction follows DNN Phi's own error.")
        else:
            why = (" There the reduction is large partly because the baseline is worse, which the absolute errors "
                   "show.")
        lines.append(f"The paper's {an['headline_pct']} % is reached at: " + "; ".join(parts) + "." + why)
    else:
        lines.append(f"No point reaches the paper's {an['headline_pct']} %; the largest reduction is "
                     f"{b['reduction_pct']:.1f} % at dt {b['dt']:g} s, R/Q {b['R_over_Q']:.3g} ({bl} "
                     f"{b[base]:.3g}, DNN Phi {b['dnn_phi']:.3g}).")
    lines += ["", "![reduction](reduction.png)", ""]
    return "\n".join(lines)


def main(argv=None):
    from experiments.cli import main as cli_main

    return cli_main(["sensitivity", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
