"""``make sweep``: a grid (or a random set) of points over any config values of an experiment, crossed with the seeds,
for every controller of the experiment, through `magic_jax.sweep` (one jitted call per chunk, sharded over the local
devices, resumable).

A point is a set of ``--set``-style overrides of the target experiment's config (``axes``: config path -> values),
e.g. ``gains.Q`` and ``gains.R`` of the simulation study (the default: a 4 x 3 Q x R map, in-distribution, constant
Phi, DNN Phi and PD, 40 seeds). Values that change what the closed loop is (a shape, the world's static settings,
the run length) cannot be swept in one compiled loop and fail with one line before any work; values that are
leaves of the controller or the world (gains, eta per terrain, observation noise) can.

Outputs under ``results/sweep/<name>/``: summary.json (the common shape: one scenario per point, plus the axes and
the throughput), ``chunks/`` (finished chunks; a rerun skips them), heatmaps of the median metric per controller
and of the DNN-vs-constant reduction over the first two axes (paper's value marked), a line plot for one axis, and
report.md. Which experiments can be swept: ``TARGETS``.

    python -m experiments sweep [--seeds 40] [--set 'axes={"gains.Q": [0.01, 0.1], "gains.R": [1, 10]}']
        [--set target=ackermann --set scenario=circle --set 'axes={"gains.gamma0": [0.5, 1.5, 5]}']
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import sys
import time

import jax
import numpy as np

from experiments import harness
from experiments.config import Config
from magic_jax.metrics import seed_statistics
from magic_jax.report import atomic_write_text, summary_dict, write_summary

# per target: (default scenario, main metric); mjx_degradation's scenarios are its runs (SWEEP_SCENARIOS there)
TARGETS = {"sim_study": ("in_distribution", "cumulative_error"), "ackermann": ("circle", "e_perp_rms"),
           "mjx_ackermann": ("circle", "e_perp_rms"), "mjx_slopes": ("slopes", "position_rmse"),
           "mjx_degradation": ("degraded", "position_rmse")}


@dataclasses.dataclass(frozen=True)
class SweepConfig(Config):
    target: str = "sim_study"              # experiment to sweep (TARGETS)
    scenario: str = ""                     # "" = the target's default scenario
    axes: dict = dataclasses.field(default_factory=lambda: {"gains.Q": [0.001, 0.01, 0.1, 1.0],
                                                            "gains.R": [0.1, 1.0, 10.0]})
    mode: str = "grid"                     # "grid": every combination; "random": n_random log-uniform points
    n_random: int = 0                      # points of a random sweep, drawn within each axis's [min, max]
    random_seed: int = 0
    controllers: tuple = ("constant_phi", "dnn_phi", "pd")
    metric: str = ""                       # "" = the target's main metric
    fixed: dict = dataclasses.field(default_factory=dict)   # overrides of the target's config at every point
    name: str = ""                         # "" = derived from target, scenario and axes
    memory_budget_mb: float = 2048.0
    chunk_points: int = -1                 # -1: from the memory budget; 0: one call (error if over budget)


def default_config() -> SweepConfig:
    return SweepConfig()


def _numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def validate_config(config: SweepConfig) -> None:
    """One clear ValueError for a bad sweep spec, before any work."""
    if config.target not in TARGETS:
        raise ValueError(f"target must be one of {list(TARGETS)}, got {config.target!r}")
    from experiments.gains import CONTROLLER_NAMES

    if not config.controllers:
        raise ValueError("controllers is empty: name at least one controller")
    unknown = [c for c in config.controllers if c not in CONTROLLER_NAMES]
    if unknown:
        raise ValueError(f"controllers: unknown {unknown}; expected some of {list(CONTROLLER_NAMES)}")
    if not config.axes:
        raise ValueError("axes is empty: give at least one config path with a list of values")
    for path, values in config.axes.items():
        if not isinstance(values, (list, tuple)) or len(values) == 0:
            raise ValueError(f"axis {path!r} needs a non-empty list of values, got {values!r}")
        for v in values:
            flat = v if isinstance(v, (list, tuple)) else [v]
            if not all(_numeric(x) and math.isfinite(x) for x in flat):
                raise ValueError(f"axis {path!r}: every value must be a finite number (or a list of them), got {v!r}")
        if path.split(".")[0] == "gains" and any(x < 0 for v in values for x in (v if isinstance(v, (list, tuple))
                                                                                   else [v])):
            raise ValueError(f"axis {path!r}: gains must be >= 0, got {values!r}")
        if "randomization" in path.split(".")[:-1] and any(x < 0 for v in values
                                                            for x in (v if isinstance(v, (list, tuple)) else [v])):
            raise ValueError(f"axis {path!r}: randomisation ranges must be >= 0, got {values!r}")
    if config.mode not in ("grid", "random"):
        raise ValueError(f"mode must be 'grid' or 'random', got {config.mode!r}")
    if config.mode == "random":
        if config.n_random < 1:
            raise ValueError(f"a random sweep needs n_random >= 1, got {config.n_random}")
        for path, values in config.axes.items():
            if not all(_numeric(v) and v > 0 for v in values) or len(values) < 2:
                raise ValueError(f"random sweeps draw log-uniformly: axis {path!r} needs >= 2 positive scalar "
                                 f"values (its range), got {values!r}")
    if not config.controllers:
        raise ValueError("controllers is empty")
    if not config.memory_budget_mb > 0:
        raise ValueError(f"memory_budget_mb must be > 0, got {config.memory_budget_mb}")
    if config.chunk_points < -1:
        raise ValueError(f"chunk_points must be -1 (auto), 0 (one call) or > 0, got {config.chunk_points}")


def points(config: SweepConfig) -> list[dict]:
    """The sweep's points, each {axis path: value}: the grid's combinations (first axis slowest), or n_random
    log-uniform draws within each axis's range (a fixed NumPy stream of ``random_seed``)."""
    axes = list(config.axes)
    if config.mode == "grid":
        return [dict(zip(axes, combo)) for combo in itertools.product(*(config.axes[a] for a in axes))]
    rng = np.random.default_rng(config.random_seed)
    lo = np.log([min(config.axes[a]) for a in axes])
    hi = np.log([max(config.axes[a]) for a in axes])
    return [dict(zip(axes, map(float, np.exp(rng.uniform(lo, hi))))) for _ in range(config.n_random)]


def _override_items(point: dict) -> list[str]:
    return [f"{k}={json.dumps(v)}" for k, v in point.items()]


def sweep_name(config: SweepConfig, scenario: str) -> str:
    if config.name:
        return config.name
    return "-".join([config.target, scenario, *[a.replace(".", "_") for a in config.axes]])


def _same_reference(a, b, key) -> bool:
    try:
        if a == b:
            return True
    except Exception:  # noqa: BLE001 - dataclasses holding arrays do not compare
        pass
    ra, rb = a(key), b(key)
    la, lb = jax.tree.leaves(ra), jax.tree.leaves(rb)
    return (jax.tree.structure(ra) == jax.tree.structure(rb) and len(la) == len(lb)
            and all(np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))


def build_points(config: SweepConfig, scenario: str, pts: list[dict], say=print):
    """Per point: the target's world params and controllers. Returns (world, wps, {name: [cp per point]},
    make_reference, n_steps, metric_fn, randomize). ValueError if a swept value changes the compiled loop.

    The targets' ``cache`` starts with the base config (the target's defaults with ``fixed``) under
    ``"sweep_base_config"``: a target whose static settings follow the config (`experiments.mjx_slopes`: which
    randomisation ranges are drawn at all) takes them from it, so points differ only in leaves."""
    from experiments.cli import EXPERIMENTS, configure

    module = EXPERIMENTS[config.target].load()
    base = configure(module.default_config(), _override_items(config.fixed))
    cache: dict = {"sweep_base_config": base}
    first, wps, cps = None, [], {n: [] for n in config.controllers}
    key = jax.random.key(0)
    for i, point in enumerate(pts):
        try:
            cfg = configure(base, _override_items(point))
        except ValueError as e:
            raise ValueError(f"sweep point {point}: {e}") from None
        try:
            world, wp, ctrl, make_ref, n_steps, metric_fn, randomize = module.sweep_target(cfg, scenario,
                                                                                           config.controllers, cache)
        except ValueError as e:
            raise ValueError(f"sweep point {point}: {e}") from None
        if first is None:
            first = (world, make_ref, n_steps, metric_fn, randomize)
        else:
            w0, r0, n0, _, z0 = first
            if world != w0 or n_steps != n0 or randomize != z0 or not _same_reference(make_ref, r0, key):
                raise ValueError(f"sweep point {point} changes the world's static settings, the run length, the "
                                 f"randomisation or the reference: such values cannot be swept in one compiled loop")
        wps.append(wp)
        for n in config.controllers:
            cps[n].append(ctrl[n])
    world, make_ref, n_steps, metric_fn, randomize = first
    return world, wps, cps, make_ref, n_steps, metric_fn, randomize, base


def _default_values(base, axes) -> dict:
    out = {}
    d = base.to_dict()
    for path in axes:
        node = d
        for part in path.split("."):
            node = node[part]
        out[path] = node
    return out


def run(seeds, config=None, out_dir=None, figures=True, verbose=True) -> dict:
    from tqdm import tqdm

    from magic_jax.sweep import SweepStore, fingerprint, run_sweep

    config = SweepConfig.coerce(config)
    validate_config(config)
    seeds = [int(s) for s in seeds]
    keys = harness.seed_keys(seeds)
    scenario = config.scenario or TARGETS[config.target][0]
    metric = config.metric or TARGETS[config.target][1]
    name = sweep_name(config, scenario)
    out_dir = out_dir or os.path.join("results", "sweep", name)
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    pts = points(config)
    world, wps, cps, make_ref, n_steps, metric_fn, randomize, base = build_points(config, scenario, pts, say)
    say(f"sweep {name}: {len(pts)} points x {len(seeds)} seeds x {len(config.controllers)} controllers "
        f"({len(pts) * len(seeds) * len(config.controllers)} runs of {n_steps} steps), {len(jax.devices())} device(s)",
        flush=True)
    budget = config.memory_budget_mb * 2**20
    chunk_points = None if config.chunk_points == -1 else config.chunk_points
    per_controller, timing = {}, {}
    total = len(pts) * len(seeds) * len(config.controllers)
    bar = tqdm(total=total, unit="run", desc=name, disable=None, smoothing=0.1)
    done_before = 0
    for cname in config.controllers:
        fp = fingerprint(config.to_dict(), scenario, cname, seeds, n_steps)
        store = SweepStore(os.path.join(out_dir, "chunks", cname), fp)

        def progress(done, tot, info, base_done=done_before):
            bar.n = base_done + done
            bar.set_postfix_str(f"{cname} chunk {info['chunk']}/{info['chunks']}")
            bar.refresh()

        m, t = run_sweep(world, wps, cps[cname], make_ref, keys, n_steps, metric_fn, randomize=randomize,
                         chunk_points=chunk_points, memory_budget_bytes=budget, store=store, progress=progress)
        per_controller[cname], timing[cname] = m, t
        done_before += len(pts) * len(seeds)
        say(f"  {cname:14s} {t['chunks_computed']}/{t['chunks']} chunks computed in {t['compute_s']:.1f} s "
            f"(first call {t['first_call_s'] or 0:.1f} s incl. compile); {t['runs']} runs", flush=True)
    bar.close()
    summary = make_summary(config, scenario, metric, name, seeds, pts, per_controller, timing, n_steps, base)
    summary["wall_s"] = time.time() - t0
    os.makedirs(out_dir, exist_ok=True)
    write_summary(out_dir, summary)
    if figures:
        figures_for(summary, out_dir)
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    say(report_markdown(summary))
    return summary


def _divergence(metrics: dict, i: int, seeds) -> dict:
    """Which seeds of point ``i`` have a NaN/inf metric: ``{n_seeds, n_finite, diverged_seeds: [{seed, step}]}`` as
    `magic_jax.rollout.divergence_record`, with ``step`` None (a sweep keeps per-run metrics, not trajectories)."""
    ok = np.all([np.isfinite(np.asarray(v[i], np.float64)).reshape(len(seeds), -1).all(axis=1)
                 for v in metrics.values()], axis=0)
    return {"n_seeds": len(seeds), "n_finite": int(ok.sum()),
            "diverged_seeds": [{"seed": int(s), "step": None} for s, good in zip(seeds, ok) if not good]}


def make_summary(config, scenario, metric, name, seeds, pts, per_controller, timing, n_steps, base) -> dict:
    scenarios = {}
    for i, point in enumerate(pts):
        stats = {c: {**{k: seed_statistics(v[i]) for k, v in m.items()}, **_divergence(m, i, seeds)}
                 for c, m in per_controller.items()}
        entry = {"point": point, "controllers": stats}
        if "constant_phi" in stats and "dnn_phi" in stats:
            entry[f"{metric}_reduction_pct_dnn_vs_constant"] = harness.reduction_pct(
                stats["constant_phi"][metric]["median"], stats["dnn_phi"][metric]["median"])
        scenarios[f"point_{i:04d}"] = entry
    best = {}
    for c in per_controller:
        # a point where every seed diverged (median NaN) is never the best
        medians = np.array([scenarios[f"point_{j:04d}"]["controllers"][c][metric]["median"] for j in range(len(pts))])
        i = int(np.nanargmin(medians)) if np.isfinite(medians).any() else 0
        best[c] = {"point": pts[i], "scenario": f"point_{i:04d}",
                   "median": scenarios[f"point_{i:04d}"]["controllers"][c][metric]["median"]}
    compute = sum(t["compute_s"] for t in timing.values())
    runs = sum(t["runs"] for t in timing.values()) if compute > 0 else 0
    cfg = dict(config.to_dict(), scenario=scenario, metric=metric, n_steps=n_steps, name=name,
               default_values=_default_values(base, config.axes))
    summary = summary_dict("sweep", seeds, cfg, scenarios)
    computed_runs = sum(t["runs"] * t["chunks_computed"] / t["chunks"] for t in timing.values())
    # after the first call of each controller (compile included) the chunks run at the steady rate
    steady_s = sum(t["compute_s"] - (t["first_call_s"] or 0.0) for t in timing.values())
    steady_runs = sum(t["runs"] * max(t["chunks_computed"] - 1, 0) / t["chunks"] for t in timing.values())
    summary["sweep"] = {
        "axes": config.axes, "n_points": len(pts), "best": best,
        "throughput": {"runs_per_s": computed_runs / compute if compute > 0 else None,
                       "closed_loop_steps_per_s": computed_runs * n_steps / compute if compute > 0 else None,
                       "steady_runs_per_s": steady_runs / steady_s if steady_s > 0 and steady_runs else None,
                       "steady_closed_loop_steps_per_s": steady_runs * n_steps / steady_s
                       if steady_s > 0 and steady_runs else None,
                       "compute_s": compute, "runs": runs, "devices": next(iter(timing.values()))["devices"],
                       "by_controller": timing}}
    return summary


def _label(v) -> str:
    return f"{v:g}" if _numeric(v) else json.dumps(v)


def _grid(summary, key_fn):
    """(values of axis 0, values of axis 1, matrix) over the first two axes; other axes at their first value."""
    axes = list(summary["sweep"]["axes"])
    a0, a1 = summary["sweep"]["axes"][axes[0]], summary["sweep"]["axes"][axes[1]]
    rest = {a: summary["sweep"]["axes"][a][0] for a in axes[2:]}
    M = np.full((len(a0), len(a1)), np.nan)
    for entry in summary["scenarios"].values():
        p = entry["point"]
        if all(p[a] == v for a, v in rest.items()) and p[axes[0]] in a0 and p[axes[1]] in a1:
            M[a0.index(p[axes[0]]), a1.index(p[axes[1]])] = key_fn(entry)
    return axes, a0, a1, M, rest


def figures_for(summary: dict, out_dir: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = summary["config"]
    metric, axes = cfg["metric"], list(summary["sweep"]["axes"])
    if cfg["mode"] != "grid":
        return
    controllers = list(next(iter(summary["scenarios"].values()))["controllers"])
    red_key = f"{metric}_reduction_pct_dnn_vs_constant"
    panels = [(c, lambda e, c=c: e["controllers"][c][metric]["median"], f"{c}: median {metric}") for c in controllers]
    if red_key in next(iter(summary["scenarios"].values())):
        panels.append(("reduction", lambda e: e[red_key], "DNN vs constant: reduction of the median [%]"))
    if len(axes) >= 2:
        fig, axs = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
        for ax, (tag, fn, title) in zip(np.atleast_1d(axs), panels):
            names, a0, a1, M, rest = _grid(summary, fn)
            im = ax.imshow(M, origin="lower", aspect="auto", cmap="viridis")
            for (r, c), v in np.ndenumerate(M):
                ax.text(c, r, f"{v:.3g}", ha="center", va="center", fontsize=7, color="w")
            ax.set_xticks(range(len(a1)), [_label(v) for v in a1], fontsize=7)
            ax.set_yticks(range(len(a0)), [_label(v) for v in a0], fontsize=7)
            ax.set_xlabel(names[1])
            ax.set_ylabel(names[0])
            pv = cfg["default_values"]
            if pv.get(names[0]) in a0 and pv.get(names[1]) in a1:
                ax.plot(a1.index(pv[names[1]]), a0.index(pv[names[0]]), "s", ms=26, mfc="none", mec="r", mew=2)
            ax.set_title(title + (f" ({rest})" if rest else "") + "; red box: the default (paper's gains)", fontsize=8)
            fig.colorbar(im, ax=ax, shrink=0.8)
        fig.tight_layout()
        harness.save_figure(fig, os.path.join(out_dir, "heatmaps.png"))
    else:
        a0 = summary["sweep"]["axes"][axes[0]]
        fig, ax = plt.subplots(figsize=(6, 4))
        scalar = all(_numeric(v) for v in a0)
        xs = a0 if scalar else list(range(len(a0)))
        for tag, fn, title in panels[:len(controllers)]:
            ys = [fn(e) for e in summary["scenarios"].values()]
            ax.plot(xs, ys, "o-", label=tag)
        if scalar and all(v > 0 for v in a0):
            ax.set_xscale("log")
        if not scalar:
            ax.set_xticks(xs, [_label(v) for v in a0], fontsize=7)
        ax.set_xlabel(axes[0])
        ax.set_ylabel(f"median {metric}")
        pv = cfg["default_values"].get(axes[0])
        if _numeric(pv):
            ax.axvline(pv, color="r", ls="--", lw=0.8, label="default (paper's gains)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        harness.save_figure(fig, os.path.join(out_dir, "lines.png"))


def report_markdown(summary: dict) -> str:
    cfg, sw = summary["config"], summary["sweep"]
    metric, axes = cfg["metric"], list(sw["axes"])
    controllers = list(next(iter(summary["scenarios"].values()))["controllers"])
    red_key = f"{metric}_reduction_pct_dnn_vs_constant"
    has_red = red_key in next(iter(summary["scenarios"].values()))
    ratio = "gains.Q" in axes and "gains.R" in axes
    head = [*axes, *(["R/Q"] if ratio else []), *[f"{c} median {metric}" for c in controllers],
            *(["DNN vs constant [%]"] if has_red else [])]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    entries = list(summary["scenarios"].values())
    for e in entries:
        p = e["point"]
        cells = [json.dumps(p[a]) for a in axes]
        if ratio:
            cells.append(f"{p['gains.R'] / p['gains.Q']:.3g}" if p["gains.Q"] > 0 else "inf")
        cells += [f"{e['controllers'][c][metric]['median']:.4g}" for c in controllers]
        if has_red:
            cells.append(f"{e[red_key]:.1f}")
        rows.append("| " + " | ".join(cells) + " |")
    lines = [f"# Sweep `{cfg['name']}`: {cfg['target']} / {cfg['scenario']}", "",
             f"{sw['n_points']} points x {summary['n_seeds']} seeds x {len(controllers)} controllers; metric "
             f"{metric} (median over seeds); the target's default values {cfg['default_values']} (for gains: the paper's "
             f"tables); device {summary['device']}; wall "
             f"{summary.get('wall_s', float('nan')):.0f} s.", "", *rows, ""]
    if has_red and ratio:
        by_ratio: dict = {}
        for e in entries:
            p = e["point"]
            if p["gains.Q"] > 0:
                by_ratio.setdefault(round(p["gains.R"] / p["gains.Q"], 12), []).append(e[red_key])
        parts = [f"R/Q = {r:g}: {min(v):.0f}..{max(v):.0f} %" if len(v) > 1 else f"R/Q = {r:g}: {v[0]:.0f} %"
                 for r, v in sorted(by_ratio.items())]
        lines += ["**Measured dependence.** DNN-vs-constant reduction of the median by R/Q: " + "; ".join(parts) + ".",
                  ""]
    lines += ["**Best point per controller** (lowest median): " + "; ".join(
        f"{c} {b['point']} ({b['median']:.4g})" for c, b in sw["best"].items()) + ".", ""]
    tp = sw["throughput"]
    if tp["runs_per_s"]:
        steady = (f"; after each controller's first call (which compiles): {tp['steady_runs_per_s']:.1f} runs/s, "
                  f"{tp['steady_closed_loop_steps_per_s']:.3g} steps/s" if tp["steady_runs_per_s"] else "")
        lines += [f"Throughput: {tp['runs_per_s']:.1f} runs/s, {tp['closed_loop_steps_per_s']:.3g} closed-loop "
                  f"steps/s over {tp['compute_s']:.1f} s of jitted calls (compile included) on {tp['devices']} "
                  f"device(s){steady}.", ""]
    lines += ["![heatmaps](heatmaps.png)" if len(axes) >= 2 else "![lines](lines.png)", ""]
    return "\n".join(lines)


def main(argv=None):
    from experiments.cli import main as cli_main

    return cli_main(["sweep", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
