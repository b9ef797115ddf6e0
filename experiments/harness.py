"""The evaluation harness every experiment shares: seeds, the Monte-Carlo of each controller, statistics,
figures, and the trained basis with train-if-missing.

Every closed loop goes through `magic_jax.rollout.run_monte_carlo` (one jit cache, analytic and MJX worlds
alike); per-seed randomisation of the world is a pure function ``randomize(world_params, key)`` vmapped with
the closed loop.
"""
from __future__ import annotations

import dataclasses
import operator
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from magic_jax.metrics import seed_statistics
from magic_jax.rollout import (check_keys, divergence_record, first_nonfinite_steps, run_monte_carlo,
                               trajectory_metrics)


def seed_keys(seeds) -> jax.Array:
    """One PRNG key per seed: ``jax.random.key(seed)``; ValueError for no seeds."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    return jnp.stack([jax.random.key(s) for s in seeds])


def step_counts(traj) -> dict:
    """Steps (over all runs) where the B_hat inversion was regularised, u was clipped, or the Gamma bound acted."""
    return {"singular_steps": int(np.asarray(traj.singular).sum()),
            "saturated_steps": int(np.asarray(traj.saturated).sum()),
            "gamma_bound_steps": int(np.asarray(traj.gamma_bounded).sum())}


def controller_statistics(traj, dt: float, metrics: dict | None = None, seeds=None) -> dict:
    """Per-controller statistics over seeds: every metric of ``trajectory_metrics`` (median, p25, p75, mean,
    std and ``n``; pass ``metrics`` when the per-run values are already computed), the ``step_counts`` and the
    ``divergence_record`` (``seeds`` names the runs). Seeds that went non-finite are left out of every
    metric's statistics (each says how many seeds it covers in ``n``) and listed with their first
    non-finite step in ``diverged_seeds``."""
    m = trajectory_metrics(traj, dt) if metrics is None else metrics
    diverged = first_nonfinite_steps(traj) >= 0
    out = {k: seed_statistics(np.where(diverged.reshape((-1,) + (1,) * (np.ndim(v) - 1)), np.nan,
                                       np.asarray(v, np.float64)))
           for k, v in m.items()}
    out.update(step_counts(traj))
    out.update(divergence_record(traj, seeds))
    return out


def fixed_reference(reference):
    """``make_reference`` for a reference that is the same for every seed (make it once per run, so the runs of
    every controller share one compiled closed loop). The reference is baked into that loop: one compilation per
    reference. `magic_jax.rollout.FixedReference` passes it as an argument instead, so references of equal shapes
    share one compilation (the analytic car's speeds); the MJX experiments keep this closure, whose constants XLA
    folds differently (their summaries have not been compared with the other form)."""
    return lambda key: reference


def seed_count(value, name: str, none_ok: bool = False):
    """``value`` as a positive number of seeds (an integer, NumPy's too; not a bool), or ``ValueError`` naming
    ``name``; with ``none_ok``, None passes as None."""
    if none_ok and value is None:
        return None
    try:
        n = operator.index(value)
    except TypeError:
        n = None
    if n is None or isinstance(value, (bool, np.bool_)) or n < 1:
        raise ValueError(f"{name} must be a positive number of seeds{' or None' if none_ok else ''}, got {value!r}")
    return n


def run_in_batches(world, world_params, cp, make_reference, keys, n_steps: int, batch_size: int | None = None,
                   randomize=None):
    """`run_monte_carlo` of ``keys`` as NumPy, in calls of ``batch_size`` seeds (None: one call of all).

    Every call has the same batch, so runs of other seed counts (a sweep over fewer seeds) share its compiled
    loop: the last call is filled up with copies of its last key, and those rows are dropped. Each seed's run is
    independent of the others under vmap. Without matrix products over the batch (PD, constant Phi) the rows are
    those of one call over all the keys, bit for bit, and so are a feature-linear basis's on one-hot features (its
    product over the batch has exact terms: the car's ceiling, and constant Phi on the ceiling's world); a DNN
    basis's products over fewer rows can round differently (the analytic car's DNN rows moved by up to 1.2e-5
    relative: docs/ackermann.md).
    """
    keys = check_keys(keys)
    b = seed_count(batch_size, "batch_size", none_ok=True)
    n = int(keys.shape[0])
    if batch_size is None or b == n:
        chunks = [keys]
    else:
        chunks = [keys[start:start + b] for start in range(0, n, b)]
        if chunks[-1].shape[0] < b:
            chunks[-1] = jnp.concatenate([chunks[-1], jnp.repeat(chunks[-1][-1:], b - chunks[-1].shape[0], axis=0)])
    parts = [jax.tree.map(np.asarray, run_monte_carlo(world, world_params, cp, make_reference, chunk, n_steps,
                                                      randomize=randomize, check=False)) for chunk in chunks]
    # one call of exactly the keys as it is; otherwise the calls' rows in order, the filled-up ones dropped
    return parts[0] if chunks[0] is keys else jax.tree.map(lambda *x: np.concatenate(x)[:n], *parts)


def constant_on_ceiling_world(controllers: dict, feature_dim: int) -> tuple[dict, dict]:
    """(``controllers`` whose basis is a ConstantBasis, in `magic_jax.basis.constant_as_feature_linear` form on
    ``feature_dim`` features; the others, as they are).

    The first are to run with the terrain-oracle ceiling's world (one-hot features, ``feature_dim`` terrains; the
    world's ``with_feature_dim``). That world has the experiment's dynamics, starts and noise (the features enter
    only the controller), and on its features the basis equals constant Phi bit for bit (for `constant_phi`'s 0/1
    entries; see `magic_jax.basis.constant_as_feature_linear`), so each run is the same bit for bit
    (``tests/test_shared_programs.py``, the tracked vehicle and the car), while PD, constant Phi and the ceiling share
    one compiled closed loop instead of two.
    """
    from magic_jax.basis import ConstantBasis, constant_as_feature_linear

    moved = {n: cp.replace(basis=constant_as_feature_linear(cp.basis, feature_dim))
             for n, cp in controllers.items() if isinstance(cp.basis, ConstantBasis)}
    return moved, {n: cp for n, cp in controllers.items() if n not in moved}


def evaluate_groups(groups, make_reference, seeds, n_steps: int, *, order, label: str = "", **kwargs):
    """`evaluate` of each (world, world params, controllers, label suffix) of ``groups`` with the same reference, seeds
    and options. Returns the stats and trajectories of all the controllers in ``order`` (the names of every
    controller of the groups: the order of the summaries and reports, whatever the order of the runs)."""
    stats, trajs = {}, {}
    width = max(len(label + g[3]) for g in groups)     # the groups' progress lines line up
    for world, world_params, controllers, suffix in groups:
        s, t = evaluate(world, world_params, controllers, make_reference, seeds, n_steps,
                        label=(label + suffix).ljust(width), **kwargs)
        stats.update(s)
        trajs.update(t)
    if sorted(stats) != sorted(order):
        raise ValueError(f"order must name every controller of the groups once: {list(order)} for {list(stats)}")
    return in_order(stats, order), in_order(trajs, order)


def in_order(d: dict, order) -> dict:
    """``d``'s entries in ``order`` (names ``d`` lacks are skipped: trajectories that were not kept)."""
    return {n: d[n] for n in order if n in d}


def evaluate(world, world_params, controllers: dict, make_reference, seeds, n_steps: int, *, randomize=None,
             stats_fn=None, label: str = "", say=print, metric: str = "cumulative_error", keep: bool = True,
             batch_size: int | None = None):
    """Run every controller over ``seeds`` (one jitted Monte-Carlo per controller) and summarise it.

    ``stats_fn(name, traj) -> dict`` replaces ``controller_statistics``; ``keep`` returns the trajectories
    (as NumPy) for figures. A seed that goes NaN/inf does not stop the run or touch the other seeds (they are
    independent under vmap): every controller's stats carry the ``divergence_record`` (``n_seeds``,
    ``n_finite``, ``diverged_seeds`` with each seed's first non-finite step) and each metric's ``n``.
    ``batch_size`` runs the seeds in calls of that many (`run_in_batches`).
    Returns (stats by controller, trajectories by controller or {}).
    """
    from tqdm import tqdm

    keys = seed_keys(seeds)
    seeds = [int(s) for s in seeds]
    stats, trajs = {}, {}
    bar = tqdm(controllers.items(), total=len(controllers), desc=label or "evaluate", unit="controller",
               leave=False, disable=None)   # shown on a terminal only; logs keep the lines below
    for name, cp in bar:
        bar.set_postfix_str(name)
        t0 = time.time()
        traj = run_in_batches(world, world_params, cp, make_reference, keys, n_steps, batch_size, randomize)
        if stats_fn is None:
            stats[name] = controller_statistics(traj, world.dt, seeds=seeds)
        else:
            stats[name] = {**stats_fn(name, traj), **divergence_record(traj, seeds)}
        if keep:
            trajs[name] = traj
        rec = stats[name]
        gone = (f"  ({rec['n_seeds'] - rec['n_finite']} of {rec['n_seeds']} seeds went non-finite: "
                f"{', '.join(str(d['seed']) for d in rec['diverged_seeds'][:5])})" if rec["diverged_seeds"] else "")
        say(f"  {label:16s} {name:24s} {time.time() - t0:6.1f} s  {metric} median {rec[metric]['median']:.4g}{gone}",
            flush=True)
    return stats, trajs


@dataclasses.dataclass(frozen=True)
class VelocityReferenceFn:
    """key -> random velocity reference (`magic_jax.reference.random_velocity_reference`); frozen and hashable, so
    runs with equal settings share one compiled closed loop."""

    v_range: tuple
    omega_range: tuple
    segment_range: tuple
    tau_smooth: float
    n_steps: int
    dt: float
    # a random reference per seed: run_monte_carlo draws them in a program of their own (magic_jax.rollout.draws_apart)
    draw_apart = True

    def __call__(self, key):
        from magic_jax.reference import random_velocity_reference

        return random_velocity_reference(key, self.n_steps, self.dt, v_range=self.v_range,
                                         omega_range=self.omega_range, segment_range=self.segment_range,
                                         tau_smooth=self.tau_smooth)


def velocity_reference_fn(r, n_steps: int, dt: float) -> VelocityReferenceFn:
    """The ``VelocityReferenceFn`` of a config's ``reference`` entry: ``v_range``, ``omega_range``,
    ``segment_range_s``, ``tau_smooth_s``."""
    return VelocityReferenceFn(tuple(r["v_range"]), tuple(r["omega_range"]), tuple(r["segment_range_s"]),
                               float(r["tau_smooth_s"]), int(n_steps), float(dt))


CONTROLLER_LABELS = {"constant_phi": "constant Phi", "dnn_phi": "DNN Phi", "pd": "PD"}


def controller_label(name: str) -> str:
    """How a report names a controller in its text: constant Phi, DNN Phi, PD (else its name)."""
    return CONTROLLER_LABELS.get(name, name)


def reduction_pct(baseline: float, ours: float) -> float:
    """(baseline - ours) / baseline in percent (NaN when either is NaN, e.g. every seed diverged)."""
    return 100.0 * (baseline - ours) / baseline


def save_figure(fig, path: str, dpi: int = 120) -> None:
    """Save a matplotlib figure atomically (temporary file in the same folder, then rename) and close it."""
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)


def tracking_error_figure(trajs: dict, dt: float, path: str, title: str, marks: dict | None = None,
                          colours=None):
    """Euclidean position error vs time: mean (thick), +-1 std (band), every run (thin), per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = colours or {"pd": "tab:gray", "constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, ax = plt.subplots(figsize=(7.0, 3.8))
    for name, traj in trajs.items():
        err = np.linalg.norm(traj.pose[..., :2] - traj.p_d, axis=-1)
        t = np.arange(err.shape[1]) * dt
        c = colours.get(name, None)
        for e in err:
            ax.plot(t, e, color=c, lw=0.4, alpha=0.15)
        mu, sd = err.mean(0), err.std(0)
        ax.fill_between(t, mu - sd, mu + sd, color=c, alpha=0.2)
        ax.plot(t, mu, color=c, lw=2.0, label=name.replace("_", " "))
    for label, tm in (marks or {}).items():
        ax.axvline(tm, color="k", ls=":", lw=1.0)
        ax.text(tm, ax.get_ylim()[1] * 0.95, f" {label}", va="top", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error ||p - p_d|| [m]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def ensure_basis(checkpoint: str, train_config, make_log=None, world=None, law=None, print_fn=print):
    """The trained basis of ``checkpoint`` as (basis, info), training it first if there is no checkpoint.

    ``train_config`` is an `experiments.train.TrainRunConfig` (``data``, ``out``, ``results``, ``train`` and, for
    its own collector, ``world``/``collector``); its ``out`` is set to ``checkpoint``. ``make_log(path)``, if given,
    writes the driving log at ``train_config["data"]`` when it is missing (otherwise `experiments.train`
    collects its own). ``world``/``law`` check the checkpoint's dimensions.
    """
    from experiments import train as train_exp
    from magic_jax.checkpoint import load_basis, read_sidecar

    if os.path.exists(checkpoint) and not os.path.isdir(checkpoint):
        read_sidecar(checkpoint)        # ValueError: a file (a pickle, a log) is not a checkpoint; never trains over it
    if not os.path.exists(os.path.join(checkpoint, "sidecar.json")):
        print_fn(f"no checkpoint at {checkpoint}: training one first")
        cfg = train_exp.TrainRunConfig.coerce(train_config).replace(out=checkpoint)
        if make_log is not None and not os.path.exists(cfg["data"]):
            make_log(cfg["data"])
        train_exp.run(cfg, print_fn=print_fn)
    return load_basis(checkpoint, world=world, law=law)


def bootstrap_reduction(baseline, ours, stat=np.mean, n: int = 4000, seed: int = 0) -> dict:
    """100 (stat(baseline) - stat(ours)) / stat(baseline) over per-seed values, with a 95 % percentile bootstrap
    interval (seeds resampled with replacement, the same resample for both: the runs are paired by seed)."""
    a, b = np.asarray(baseline, np.float64), np.asarray(ours, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(f"need two paired 1-D samples of >= 2 seeds, got {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, (n, a.size))
    sa, sb = stat(a[idx], axis=1), stat(b[idx], axis=1)
    boot = 100.0 * (sa - sb) / sa
    return {"value": float(100.0 * (stat(a) - stat(b)) / stat(a)), "ci95": [float(np.percentile(boot, 2.5)),
                                                                            float(np.percentile(boot, 97.5))],
            "n_boot": n}


def reductions_with_ceiling(per_seed: dict, baseline: str = "constant_phi", ceiling: str | None = "oracle_phi",
                            n_boot: int = 4000) -> dict:
    """Every controller's reduction of a per-seed metric against ``baseline`` (median and mean over seeds, each with
    its paired bootstrap 95 % interval), and, where the ``ceiling`` controller ran, the ceiling's reduction and the
    share of it each controller reaches (reduction / ceiling's reduction, on the median and on the mean)."""
    if baseline not in per_seed:
        raise ValueError(f"baseline {baseline!r} did not run; ran {sorted(per_seed)}")
    out = {}
    for name, values in per_seed.items():
        if name == baseline:
            continue
        out[name] = {stat: bootstrap_reduction(per_seed[baseline], values, fn, n_boot)
                     for stat, fn in (("median", np.median), ("mean", np.mean))}
    if ceiling is not None and ceiling in out:
        for name, r in out.items():
            for stat in ("median", "mean"):
                top = out[ceiling][stat]["value"]
                r[stat]["share_of_ceiling"] = float(r[stat]["value"] / top) if top > 0 else None
    return out


def reductions_table(red: dict, baseline: str = "constant Phi") -> str:
    """Markdown table of ``harness.reductions_with_ceiling``: reduction vs ``baseline`` (median, mean) with the
    bootstrap interval, and the share of the ceiling's reduction."""
    if not red:
        return ""

    def cell(r):
        share = r.get("share_of_ceiling")
        return (f"{r['value']:+.1f}% [{r['ci95'][0]:+.1f}, {r['ci95'][1]:+.1f}]"
                + ("" if share is None else f" ({100 * share:.0f}% of ceiling)"))

    lines = [f"| controller | reduction vs {baseline}, median [95% CI] | reduction, mean [95% CI] |", "|---|---|---|"]
    for name, r in red.items():
        lines.append(f"| {name} | {cell(r['median'])} | {cell(r['mean'])} |")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class BasisStatistics:
    """What the whitened controllers (``dnn_phi_white*``, `experiments.gains`) take from a basis's training log:
    the regressor information of the basis and of constant Phi (`magic_jax.basis.regressor_information`)."""

    F_dnn: np.ndarray
    F_const: np.ndarray
    rows: int


def basis_statistics(basis, log, B_n, max_rows: int = 50_000) -> BasisStatistics:
    """``BasisStatistics`` over the valid steps of a `magic_jax.dataset.DrivingLog` (every k-th step, at most
    ``max_rows``; deterministic); ``B_n`` gives constant Phi's shape (n, m)."""
    from magic_jax.basis import constant_phi, regressor_information

    valid = log.valid_steps()
    x, e, u = (np.asarray(a)[valid] for a in (log.x, log.E, log.u))
    if x.shape[0] == 0:
        raise ValueError("the driving log has no valid steps")
    stride = max(1, x.shape[0] // max_rows)
    x, e, u = x[::stride], e[::stride], u[::stride]
    F = lambda b: np.asarray(regressor_information(b, x, e, u), np.float64)  # noqa: E731
    return BasisStatistics(F_dnn=F(basis), F_const=F(constant_phi(*np.shape(B_n))), rows=int(x.shape[0]))


def training_log(info: dict, default_path: str):
    """The driving log a checkpoint was trained on: its sidecar's path if that file still has the recorded hash,
    else ``default_path`` (checked against the same hash); ValueError if neither matches."""
    from magic_jax import dataset

    data = info.get("sidecar", {}).get("data", {})
    want = data.get("sha256")
    for path in dict.fromkeys([data.get("path"), default_path]):
        if path and os.path.exists(path):
            log, meta = dataset.load_log(path)
            if want is None or (meta.get("sha256") or dataset.log_hash(log)) == want:
                return log
    raise ValueError(f"the checkpoint's training log (sha256 {want}) is neither at {data.get('path')} nor at "
                     f"{default_path}; rerun make train")


def seed_text(seeds) -> str:
    """How a report names its seed set, so a reader can rerun it (``make eval SEED_LIST=...``): a range as
    "seeds a-b", anything else listed."""
    seeds = [int(s) for s in seeds]
    if seeds and seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"seeds {seeds[0]}-{seeds[-1]}"
    return "seeds " + ",".join(str(s) for s in seeds)


def sensitivity_digest(path: str) -> dict | None:
    """What a report says of `experiments.sensitivity`'s results, read from its summary.json (None if absent): the
    reduction at the paper's point, and where the paper's headline is reached (or the largest reduction; where the
    paper gives no number, that it gives none)."""
    import json

    if not os.path.exists(path):
        return None
    with open(path) as f:
        s = json.load(f)
    an = s["scenarios"]["points"]["analysis"]
    ref, reached, best = an["paper_point"], an["points_reaching_headline"], an["best"]
    base = an.get("baseline", "constant_phi")
    vs = "" if base == "constant_phi" else f" (DNN Phi vs {controller_label(base)})"
    text = f"at the paper's point{vs} {ref['reduction_pct']:.1f} %; " if ref else ""
    if an["headline_pct"] is None:
        text += (f"the paper gives no number to hold it against; the largest is {best['reduction_pct']:.1f} % at dt "
                 f"{best['dt']:g} s, R/Q {best['R_over_Q']:.3g}.")
    elif reached:
        text += (f"{an['headline_pct']} % is reached at {len(reached)} point(s), e.g. dt {reached[0]['dt']:g} s, "
                 f"R/Q {reached[0]['R_over_Q']:.3g}, where {controller_label(base)}'s median error is "
                 f"{reached[0][base]:.3g}" + (f" ({reached[0][f'{base}_vs_paper_point']:.1f}x its "
                                              f"error at the paper's point)." if ref else "."))
    else:
        text += (f"no point reaches {an['headline_pct']} %; the largest is {best['reduction_pct']:.1f} % at dt "
                 f"{best['dt']:g} s, R/Q {best['R_over_Q']:.3g}.")
    return {"path": path, "n_seeds": s["n_seeds"], "seeds": s["seeds"], "text": text}


def attach_sensitivity(summary: dict, out_dir: str, folder: str) -> None:
    """Put the digest of the sensitivity results in ``folder`` (beside ``out_dir``, e.g. "sensitivity") into
    ``summary["sensitivity"]``, where they exist."""
    sens = sensitivity_digest(os.path.join(os.path.dirname(os.path.abspath(out_dir)), folder, "summary.json"))
    if sens:
        summary["sensitivity"] = sens


def sensitivity_lines(summary: dict, folder: str, command: str) -> list:
    """The report's Sensitivity section: the link to ``../folder/report.md``, the command that makes it, and the
    digest that `attach_sensitivity` put into the summary (or that it was not run)."""
    sens = summary.get("sensitivity")
    return ["## Sensitivity", "",
            "The reduction against R/Q and the control period, with the paper's gains marked: "
            f"[../{folder}/report.md](../{folder}/report.md) (`{command}`)."
            + (f" From its summary.json ({sens['n_seeds']} seeds): {sens['text']}" if sens else
               " Not run for this report."), ""]
