"""Sensitivity of an experiment's headline reduction: DNN Phi vs constant Phi as a function of R/Q and of the control
period, with the paper's gains marked (a number with its region, not a single number).

Two sweeps of `experiments.sweep` on the target (``target``: the simulation study, or the MJX slopes; same seeds,
same checkpoint, the paper's scenario):

* R/Q: the grid ``qr_axes`` of Q x R at the paper's control period;
* control period: for each dt of ``periods`` (a fixed override: the world's period, so the run length in steps
  changes; one compiled loop per period), the R axis ``period_axes`` at the paper's Q.

The report (``results/sensitivity/report.md``, or ``results/sensitivity_mjx_slopes/``, from its summary.json)
tabulates every point's median metric of both controllers and the reduction, marks the paper's point (its gain
table, dt 0.05 s), states in which region the paper's headline reduction is reached (sim study: 90.1 % of the
cumulative error; slopes: 53 % of the position RMSE, which the paper states of the mean, here of the median) and
what the baseline's absolute error is there against the paper's point. The default scenario and gains stay the
paper's; nothing is tuned.

    python -m experiments sensitivity [--seeds 40] [--set periods=[0.025,0.05]] [--out results/sensitivity]
    python -m experiments sensitivity --set target=mjx_slopes --out results/sensitivity_mjx_slopes
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from experiments import sim_study
from experiments.config import Config
from magic_jax.report import atomic_write_text, summary_dict, write_summary


# per target: (scenario, metric, gain table, headline reduction [%], config path of the control period)
TARGETS = {"sim_study": ("in_distribution", "cumulative_error", "sim", sim_study.PAPER_REDUCTION_PCT, "world.dt"),
           "mjx_slopes": ("slopes", "position_rmse", "slopes", 53.0, "eval.dt")}   # mjx_slopes.PAPER_IMPROVEMENT_PCT


# per target: the Q x R grid and the R axis of the period sweep, each holding the paper's gains
AXES = {"sim_study": ({"gains.Q": [0.001, 0.01, 0.1, 1.0], "gains.R": [0.1, 1.0, 10.0]}, {"gains.R": [0.1, 1.0, 10.0]}),
        "mjx_slopes": ({"gains.Q": [0.01, 0.1, 1.0], "gains.R": [0.5, 5.0, 50.0]}, {"gains.R": [0.5, 5.0, 50.0]})}


@dataclasses.dataclass(frozen=True)
class SensitivityConfig(Config):
    target: str = "sim_study"          # TARGETS; the fields below left at their defaults follow the target
    scenario: str = ""                 # "" = the target's
    qr_axes: dict = dataclasses.field(default_factory=dict)      # {} = the target's (AXES)
    periods: tuple = (0.025, 0.05, 0.1)
    period_axes: dict = dataclasses.field(default_factory=dict)  # {} = the target's (AXES)
    controllers: tuple = ("constant_phi", "dnn_phi")
    headline_pct: float = -1.0         # < 0: the target's headline (TARGETS)
    paper_dt: float = 0.05
    fixed: dict = dataclasses.field(default_factory=dict)   # overrides of the sim study at every point (e.g. duration_s)


def default_config() -> SensitivityConfig:
    return SensitivityConfig()


def resolved(config: SensitivityConfig) -> SensitivityConfig:
    """``config`` with the target's scenario and headline where they are left at their defaults."""
    if config.target not in TARGETS:
        raise ValueError(f"target must be one of {list(TARGETS)}, got {config.target!r}")
    scenario, _, _, headline, _ = TARGETS[config.target]
    qr, per = AXES[config.target]
    return config.replace(scenario=config.scenario or scenario,
                          headline_pct=headline if config.headline_pct < 0 else config.headline_pct,
                          qr_axes=dict(config.qr_axes) or qr, period_axes=dict(config.period_axes) or per)


def _points(summary: dict, dt: float, paper, metric: str = "cumulative_error") -> list[dict]:
    """One row per sweep point: dt, Q, R (the paper's where the sweep does not vary them), both medians, reduction."""
    rows = []
    for entry in summary["scenarios"].values():
        p, c = entry["point"], entry["controllers"]
        q, r = float(p.get("gains.Q", paper.Q)), float(p.get("gains.R", paper.R))
        rows.append({"dt": dt, "Q": q, "R": r, "R_over_Q": r / q if q > 0 else float("inf"),
                     "constant_phi": c["constant_phi"][metric]["median"], "dnn_phi": c["dnn_phi"][metric]["median"],
                     "reduction_pct": entry[f"{metric}_reduction_pct_dnn_vs_constant"]})
    return rows


def analyse(rows: list[dict], paper, config: SensitivityConfig) -> dict:
    """Marks the paper's point in ``rows`` (in place, with every row's errors relative to it) and returns where the
    headline reduction is reached, the paper's point and the best point."""
    config = resolved(config)
    for r in rows:
        r["paper_point"] = bool(np.isclose(r["Q"], paper.Q) and np.isclose(r["R"], paper.R)
                                and np.isclose(r["dt"], config.paper_dt))
    ref = next((r for r in rows if r["paper_point"]), None)
    if ref is not None:
        for r in rows:
            r["constant_phi_vs_paper_point"] = r["constant_phi"] / ref["constant_phi"]
            r["dnn_phi_vs_paper_point"] = r["dnn_phi"] / ref["dnn_phi"]
    return {"paper_point": ref, "headline_pct": config.headline_pct,
            "points_reaching_headline": [r for r in rows if r["reduction_pct"] >= config.headline_pct],
            "best": max(rows, key=lambda r: r["reduction_pct"])}


DEFAULT_OUT = "results/sensitivity"


def default_out(target: str) -> str:
    """Where a target's sensitivity goes unless ``--out`` says otherwise (the reports link these folders)."""
    return DEFAULT_OUT if target == "sim_study" else f"{DEFAULT_OUT}_{target}"


def run(seeds, config=None, out_dir=None, figures=True, verbose=True) -> dict:
    from experiments import gains as paper_gains
    from experiments import sweep

    config = resolved(SensitivityConfig.coerce(config))
    _, metric, table, _, dt_path = TARGETS[config.target]
    if out_dir is None:
        from magic_jax.report import check_writable

        out_dir = default_out(config.target)
        check_writable(out_dir, "--out")
    if not config.periods:
        raise ValueError("periods must hold at least one control period")
    if any(not float(dt) > 0 for dt in config.periods):
        raise ValueError(f"periods must be > 0 s, got {list(config.periods)}")
    paper = paper_gains.table(table)
    common = dict(target=config.target, scenario=config.scenario, controllers=tuple(config.controllers),
                  metric=metric)
    sweeps = {"qr": sweep.run(seeds, sweep.SweepConfig(**common, axes=dict(config.qr_axes), fixed=dict(config.fixed),
                                                       name="sensitivity-qr"),
                              out_dir=os.path.join(out_dir, "qr"), figures=figures, verbose=verbose)}
    rows = _points(sweeps["qr"], config.paper_dt, paper, metric)
    for dt in config.periods:
        if abs(float(dt) - config.paper_dt) < 1e-12 and set(config.period_axes) <= set(config.qr_axes):
            continue   # the R/Q grid already holds these points
        s = sweep.run(seeds, sweep.SweepConfig(**common, axes=dict(config.period_axes),
                                               fixed={**config.fixed, dt_path: float(dt)},
                                               name=f"sensitivity-dt{dt:g}"),
                      out_dir=os.path.join(out_dir, f"dt_{dt:g}"), figures=figures, verbose=verbose)
        sweeps[f"dt_{dt:g}"] = s
        rows += _points(s, float(dt), paper, metric)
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
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.harness import save_figure

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.8))
    for dt in sorted({r["dt"] for r in rows}):
        sel = sorted((r for r in rows if r["dt"] == dt), key=lambda r: r["R_over_Q"])
        x = [r["R_over_Q"] for r in sel]
        ax0.plot(x, [r["reduction_pct"] for r in sel], "o-", label=f"dt {dt:g} s")
        ax1.plot(x, [r["constant_phi"] for r in sel], "o-", label=f"constant Phi, dt {dt:g} s")
        ax1.plot(x, [r["dnn_phi"] for r in sel], "x--", label=f"DNN Phi, dt {dt:g} s")
    for r in rows:
        if r["paper_point"]:
            ax0.plot(r["R_over_Q"], r["reduction_pct"], "k*", ms=14, label="paper's gains")
            ax1.plot(r["R_over_Q"], r["constant_phi"], "k*", ms=14)
    ax0.axhline(config.headline_pct, color="k", ls=":", lw=1.0)
    ax0.text(ax0.get_xlim()[0], config.headline_pct, " paper's headline", va="bottom", fontsize=8)
    for ax in (ax0, ax1):
        ax.set_xscale("log")
        ax.set_xlabel("R / Q")
        ax.grid(alpha=0.3)
    ax1.set_yscale("log")
    metric = TARGETS[config.target][1].replace("_", " ")
    ax0.set_ylabel(f"reduction of the median {metric} [%]")
    ax1.set_ylabel(f"median {metric}")
    ax0.legend(fontsize=7)
    ax1.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)


def report_markdown(summary: dict) -> str:
    cfg = summary["config"]
    body = summary["scenarios"]["points"]
    rows, an = body["rows"], body["analysis"]
    target = cfg.get("target", "sim_study")
    metric = cfg.get("metric", "cumulative_error").replace("_", " ")
    table = {"sim": "tab:control_coeffs_sim", "slopes": "tab:control_coeffs_slopes"}[cfg.get("gain_table", "sim")]
    command = "python -m experiments sensitivity" + ("" if target == "sim_study" else f" --set target={target}")
    lines = [f"# Sensitivity of the {target.replace('_', ' ')} reduction ({cfg['scenario']})", "",
             f"{summary['n_seeds']} seeds per point; DNN Phi vs constant Phi, reduction of the median {metric}. "
             f"The paper's point: Q {cfg['paper_gains']['Q']}, R {cfg['paper_gains']['R']} "
             f"({table}), dt {cfg['paper_dt']} s (marked *). Made by `{command}`; every point is a sweep point of "
             "`make sweep` (qr/, dt_*/ beside this report).", "",
             "| dt [s] | Q | R | R/Q | constant Phi | DNN Phi | reduction [%] | constant Phi / paper point |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["dt"], r["R_over_Q"], r["Q"])):
        mark = " *" if r["paper_point"] else ""
        rel = r.get("constant_phi_vs_paper_point")
        lines.append(f"| {r['dt']:g}{mark} | {r['Q']:g} | {r['R']:g} | {r['R_over_Q']:.3g} | {r['constant_phi']:.4g} | "
                     f"{r['dnn_phi']:.4g} | {r['reduction_pct']:.1f} | {'-' if rel is None else f'{rel:.2f}x'} |")
    lines.append("")
    ref, reached = an["paper_point"], an["points_reaching_headline"]
    if ref is not None:
        lines.append(f"At the paper's point the reduction is {ref['reduction_pct']:.1f} % (paper: "
                     f"{an['headline_pct']} %).")
    if reached:
        parts = [f"dt {r['dt']:g} s, R/Q {r['R_over_Q']:.3g} (constant Phi {r['constant_phi']:.3g}"
                 + (f", {r['constant_phi_vs_paper_point']:.1f}x its error at the paper's point" if ref else "")
                 + f"; DNN Phi {r['dnn_phi']:.3g})" for r in reached]
        lines.append(f"The paper's {an['headline_pct']} % is reached at: " + "; ".join(parts) + ". There the "
                     "reduction is large partly because the baseline is worse, which the absolute errors show.")
    else:
        b = an["best"]
        lines.append(f"No point reaches the paper's {an['headline_pct']} %; the largest reduction is "
                     f"{b['reduction_pct']:.1f} % at dt {b['dt']:g} s, R/Q {b['R_over_Q']:.3g} (constant Phi "
                     f"{b['constant_phi']:.3g}, DNN Phi {b['dnn_phi']:.3g}).")
    lines += ["", "![reduction](reduction.png)", ""]
    return "\n".join(lines)


def main(argv=None):
    from experiments.cli import main as cli_main

    return cli_main(["sensitivity", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
