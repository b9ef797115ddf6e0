"""Track degradation (`tab:tracking_error_fault`) in MuJoCo/MJX: PD vs constant Phi vs DNN Phi on a figure 8.

Scenario (``default_config``): flat concrete (a consistent indoor floor, like CAST), a figure 8 of 4 m x 2 m
with a 30 s period, two laps. The right track's commanded speed is cut by 70 % by a step function of period
3 s (on for 1.5 s, off for 1.5 s), downstream of and opaque to the controller (`envs.mjx_tracked.Degradation`).
Controllers: (a) nonlinear PD (`eq:main_controller` without adaptation), (b) constant Phi and (c) DNN Phi
with `eq:adapt_law`, all with the gains of `tab:control_coeffs_slopes` (the paper gives no separate GVR-Bot
gains for this experiment); the DNN is the one trained on the slopes (`experiments.mjx_slopes`), not
retrained. 40 runs per controller (start pose noise, floor friction +-5 %); the same runs without the fault
are reported too.

Input limits: by default the controller does not clip u (the paper gives no limit); the vehicle limits itself,
as the GVR-Bot's internal speed controller does (MJCF track-speed ctrlrange, torque forcerange). The faulted
runs are repeated with a controller-side box |u_v| <= 1 m/s, |u_omega| <= 3 rad/s (``box_u_limits``). In our
runs constant Phi loses control under the box (its estimate of the switching plant passes close to singular,
where it asks for u outside the box) and tracks well without it; the report gives both, with the diagnostics.

`sweep_target` runs the same runs as sweep points (`make sweep`; `make sensitivity-degradation`: DNN Phi's reduction
against PD over R/Q and the control period ``eval.dt``, linked from the report).

    python -m experiments mjx_degradation [--seeds 40 | --seed-list 3,5] [--set a.b=value] [--out DIR]
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld, no_degradation, paper_degradation
from experiments import gains as paper_gains
from experiments import harness, mjx_common, mjx_slopes
from experiments.config import AdaptationChoice, Config, Gains
from magic_jax.reference import PositionReference, figure8_trajectory
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary

PAPER_RMSE = {"pd": 0.102, "constant_phi": 0.079, "dnn_phi": 0.070}   # tab:tracking_error_fault
PAPER_IMPROVEMENT_PCT = {"constant_phi": 23.0, "dnn_phi": 31.0}
CONTROLLERS = ("pd", "constant_phi", "dnn_phi")   # the paper's rows
# ours (docs/choices.md, "never worse than constant Phi"), run beside the paper's in the faulted runs
EXTRA_CONTROLLERS = ("constant_phi_proj", *paper_gains.NEVER_WORSE)
# the ceiling: a basis that knows the fault state, with dB fitted per state from the PD runs (theta_0 exact, and 0)
ORACLES = ("oracle_phi", "oracle_phi_theta0_zero")


class FaultOracleWorld:
    """The MJX world whose observed features are the one-hot fault state [off, on] of the run's own fault clock
    (``params.degradation``, per-seed randomised phase and period included): what a basis that knows the fault
    reads. Everything else (dynamics, noise, starts) is the wrapped world's, so its runs pair with it seed by seed."""

    feature_dim = 2

    def __init__(self, world):
        self.world = world

    def __getattr__(self, name):
        return getattr(self.world, name)

    def observe(self, params, state):
        obs = self.world.observe(params, state)
        on = self.world.degradation_active(params.degradation, state.t)
        return obs.replace(features=jnp.stack([1.0 - on, on]).astype(obs.features.dtype))


def fault_masks(world, params, randomize, seeds, n_steps: int) -> np.ndarray:
    """(runs, n_steps) bool: the fault is on at each control step's start, on each run's own (randomised) clock."""
    import jax

    from magic_jax.rollout import RANDOMIZE_STREAM

    keys = harness.seed_keys(seeds)
    times = world.control_times(n_steps)
    if randomize is None:
        degs = jax.vmap(lambda k: params.degradation)(keys)
    else:
        degs = jax.vmap(lambda k: randomize(params, jax.random.fold_in(k, RANDOMIZE_STREAM)).degradation)(keys)
    return np.asarray(jax.vmap(lambda d: world.degradation_active(d, times))(degs)) > 0


@dataclasses.dataclass(frozen=True)
class Figure8Config(Config):
    center: tuple = (0.0, 0.0)
    size: float = 2.0
    period_s: float = 30.0
    laps: int = 2


@dataclasses.dataclass(frozen=True)
class FaultConfig(Config):
    """The right track's fault (`tab:tracking_error_fault`): speed x (1 - factor) on a square wave."""

    factor: float = 0.7
    period_s: float = 3.0
    duty: float = 0.5


@dataclasses.dataclass(frozen=True)
class DegradationEvalConfig(Config):
    dt: float = mjx_common.TRAIN_DT    # [s] control period (the paper's 20 Hz)
    init_noise: tuple = (0.05, 0.05, 0.03)
    friction_jitter: tuple = (0.05,)
    # per-seed randomisation (envs.mjx_randomization), the fault's factor, period and phase included
    randomization: mjx_common.RandomizationConfig = dataclasses.field(
        default_factory=lambda: mjx_common.FAULT_RANDOMIZATION)


@dataclasses.dataclass(frozen=True)
class DegradationConfig(Config):
    slopes_config: mjx_slopes.SlopesConfig = dataclasses.field(default_factory=mjx_slopes.SlopesConfig)  # the DNN
    figure8: Figure8Config = dataclasses.field(default_factory=Figure8Config)
    degradation: FaultConfig = dataclasses.field(default_factory=FaultConfig)
    eval: DegradationEvalConfig = dataclasses.field(default_factory=DegradationEvalConfig)
    gains: Gains = dataclasses.field(default_factory=lambda: paper_gains.table("slopes"))
    u_limits: tuple | None = None     # None: no controller-side clip; the vehicle's actuators limit it
    # Sensitivity: the same faulted runs with a controller-side box on (u_v, u_omega) (None to skip).
    box_u_limits: tuple | None = ((-1.0, -3.0), (1.0, 3.0))
    adaptation: AdaptationChoice = AdaptationChoice(law="diagonal")
    sysid_dir: str = "results/sysid"
    with_nominal: bool = True         # also run every controller without the fault
    controllers: tuple = EXTRA_CONTROLLERS   # run beside the paper's CONTROLLERS in the runs of ``extra_runs``
    oracles: tuple = ORACLES                 # the ceiling, in the faulted runs of ``extra_runs``
    extra_runs: tuple = ("degraded", "nominal", "degraded_box_limits")
    projection_rho: float = paper_gains.PROJECTION_RHO


def default_config() -> DegradationConfig:
    return DegradationConfig()


def load_dnn(config: dict, print_fn=print):
    """The slopes-trained basis (training it on the slopes first if no checkpoint exists)."""
    return mjx_common.slopes_basis(config["slopes_config"], print_fn=print_fn)


def floor_world(dt: float = mjx_common.TRAIN_DT):
    """The MJX tracked vehicle on flat concrete (a consistent indoor floor, like CAST) at control period ``dt``."""
    return MjxTrackedWorld(flat_scene(terrain_names=("concrete",)), dt=float(dt))


def figure8_reference(config, dt: float):
    """(reference, start pose [x, y, psi], n_steps): the figure 8 of ``config.figure8`` followed by position
    (`eq:v_I_error`, `eq:kinematic_angle` with the config's gains), starting at its centre along its initial
    heading, for ``laps`` periods at control period ``dt``."""
    f8 = config["figure8"]
    n_steps = round(f8["laps"] * f8["period_s"] / dt)
    traj8 = figure8_trajectory(jnp.asarray(f8["center"], jnp.float32), f8["size"], f8["period_s"])
    _, v_d0, _ = traj8.desired(0.0)
    psi0 = float(jnp.arctan2(v_d0[1], v_d0[0]))
    reference = PositionReference(trajectory=traj8, gains=mjx_common.position_gains(config["gains"]))
    return reference, [f8["center"][0], f8["center"][1], psi0], n_steps


def configured_fault(config):
    """The right track's fault of ``config.degradation`` (`tab:tracking_error_fault`: -70 % on a 3 s square wave)."""
    d = config["degradation"]
    return paper_degradation().replace(factor=jnp.float32(d["factor"]), period=jnp.float32(d["period_s"]),
                                       duty=jnp.float32(d["duty"]))


# the runs of `run` a sweep can name as its scenario: (fault on, which input limits)
SWEEP_SCENARIOS = {"degraded": (True, "u_limits"), "nominal": (False, "u_limits"),
                   "degraded_box_limits": (True, "box_u_limits")}


def sweep_target(config, scenario: str, names, cache: dict):
    """What `experiments.sweep` runs at one point (see `experiments.mjx_slopes.sweep_target`): one run of `run`,
    scenario "degraded" (the paper's headline: the fault on, `tab:tracking_error_fault`), "nominal" (no fault) or
    "degraded_box_limits" (the fault with the controller-side box ``box_u_limits``).

    The gains, the fault's factor, period and duty, the randomisation's ranges and the per-step noise levels are
    leaves (`experiments.mjx_slopes.sweep_randomization` for the last two); the control period ``eval.dt`` and
    the figure 8 change the compiled loop (one sweep per value, as `experiments.sensitivity` does for dt). The
    ceiling rows (``oracle_phi``) need dB fitted from this run's PD trajectories and are not sweep controllers."""
    import functools
    import json

    from magic_jax.rollout import trajectory_metrics

    config = DegradationConfig.coerce(config)
    base_config = DegradationConfig.coerce(cache.get("sweep_base_config", config))
    if scenario not in SWEEP_SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r} for mjx_degradation; expected one of {list(SWEEP_SCENARIOS)}")
    oracles = [n for n in names if n.startswith("oracle_phi")]
    if oracles:
        raise ValueError(f"{oracles}: the ceiling needs dB fitted from the PD runs of `run` and is not a sweep "
                         "controller of mjx_degradation")
    fault_on, limits_key = SWEEP_SCENARIOS[scenario]
    limits = config[limits_key]
    if limits is None and limits_key == "box_u_limits":
        raise ValueError("scenario 'degraded_box_limits' needs box_u_limits (it is None)")
    mjx_common.input_limits(limits)     # a bad limit fails here, before the basis
    wkey = json.dumps(["world", config.eval.dt])
    if wkey not in cache:
        w = floor_world(config.eval.dt)
        cache[wkey] = (w, w.default_params())
    world, base = cache[wkey]
    randomize, ranges, levels = mjx_slopes.sweep_randomization(config, base_config, world)
    nkey = json.dumps(["nominal", config.sysid_dir])
    if nkey not in cache:
        cache[nkey] = mjx_common.nominal_model(config["sysid_dir"])
    A, B, _ = cache[nkey]
    basis, info = None, None
    if any(n.startswith("dnn_phi") for n in names):
        if "basis" not in cache:
            cache["basis"] = load_dnn(config)
        basis, info = cache["basis"]
    if any(n in paper_gains.NEVER_WORSE for n in names) and "stats" not in cache:
        cache["stats"] = mjx_common.basis_statistics(config["slopes_config"], basis, info, B)
    reference, start, n_steps = figure8_reference(config, world.dt)
    deg = configured_fault(config) if fault_on else no_degradation()
    params = mjx_common.seed_params(base, start, config["eval"]["init_noise"]).replace(
        randomization=ranges, degradation=deg, **levels)
    controllers = mjx_common.controllers(config, A, B, world.dt, names, basis, info, u_limits=limits,
                                         stats=cache.get("stats"))
    return (world, params, controllers, harness.fixed_reference(reference), n_steps,
            functools.partial(trajectory_metrics, dt=world.dt), randomize)


def _shade_fault(ax, duration, deg):
    t = 0.0
    while t < duration:
        ax.axvspan(t, min(t + deg["duty"] * deg["period_s"], duration), color="tab:orange", alpha=0.08, lw=0)
        t += deg["period_s"]


def figures(trajs: dict, dt: float, deg: dict, out_dir: str, n_runs: int):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"pd": "tab:gray", "constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    for ax, name in zip(axes, CONTROLLERS):
        traj = trajs[name]
        err = np.linalg.norm(traj.pose[..., :2] - traj.p_d, axis=-1)
        t = np.arange(err.shape[1]) * dt
        _shade_fault(ax, t[-1], deg)
        for e in err:
            ax.plot(t, e, color=colours[name], lw=0.4, alpha=0.15)
        ax.plot(t, err.mean(0), color=colours[name], lw=2.0)
        ax.set_title(f"{name.replace('_', ' ')}: RMSE {np.sqrt((err ** 2).mean(1)).mean():.3f} m")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position error [m] (shaded: fault on)")
    fig.suptitle(f"MJX track degradation: right track -{deg['factor'] * 100:.0f} %, {deg['period_s']} s step period, "
                 f"{n_runs} runs")
    fig.tight_layout()
    harness.save_figure(fig, os.path.join(out_dir, "tracking_error.png"))
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ref = trajs["pd"].p_d[0]
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="desired")
    for name in CONTROLLERS:
        p = trajs[name].pose[0]
        ax.plot(p[:, 0], p[:, 1], color=colours[name], lw=1.2, label=name.replace("_", " "))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("figure 8, run 0")
    fig.tight_layout()
    harness.save_figure(fig, os.path.join(out_dir, "paths.png"))


def fault_plant_fit(world, traj, deg, on=None) -> dict:
    """Least-squares control-matrix error dB (y = dB u) over a non-adaptive run, for fault-on and fault-off intervals.

    y[k] is the residual of interval [k-1, k], driven by u[k-1] (`magic_jax.residual`); an interval counts as
    fault-on when the fault is on at its start (the fault switches on control-step boundaries): by ``on`` (runs,
    steps) when given (each run's own clock, `fault_masks`), else by ``deg``'s clock. Returns
    ``{"on": dB, "off": dB}`` as nested lists (n, m), each with its B_n + dB singular values.
    """
    y = np.asarray(traj.y)[:, 1:].reshape(-1, np.shape(traj.y)[-1])
    u = np.asarray(traj.u)[:, :-1]
    if on is None:
        on_at = np.asarray(world.degradation_active(deg, world.control_times(u.shape[1]))) > 0   # the world's clock
        on = np.broadcast_to(on_at, u.shape[:2]).reshape(-1)
    else:
        on = np.asarray(on)[:, :u.shape[1]].reshape(-1)
    u = u.reshape(-1, u.shape[-1])
    out = {}
    for label, mask in (("on", on), ("off", ~on)):
        if mask.sum() < 4 * u.shape[-1]:
            continue
        dB = np.linalg.lstsq(u[mask], y[mask], rcond=None)[0].T
        out[label] = {"dB": dB.tolist()}
    return out


def theta_needed(traj, dB, theta0) -> dict:
    """How far theta_hat must move for B_n + Phi theta to equal B_n + dB, against how far it moved.

    Per logged step, theta* = argmin |Phi theta - dB| (least squares over the n m entries); returns the median
    over runs and steps of |theta* - theta_0|, the relative residual of that fit, and the largest
    |theta_hat - theta_0| reached.
    """
    phi = np.asarray(traj.phi, np.float64)
    P = phi.reshape((-1,) + (phi.shape[-3] * phi.shape[-2], phi.shape[-1]))
    target = np.asarray(dB, np.float64).reshape(-1)
    th = np.einsum("skn,n->sk", np.linalg.pinv(P), target)
    resid = np.linalg.norm(np.einsum("snk,sk->sn", P, th) - target, axis=-1) / max(np.linalg.norm(target), 1e-12)
    theta0 = np.asarray(theta0, np.float64)
    moved = np.linalg.norm(np.asarray(traj.theta, np.float64) - theta0, axis=-1)
    return {"needed_median": float(np.median(np.linalg.norm(th - theta0, axis=-1))),
            "fit_residual_median": float(np.median(resid)), "moved_max": float(moved.max())}


def sigma_figure(by_setting: dict, B, dt: float, deg: dict, path: str):
    """Smallest singular value of B_n + Phi theta_hat over time (mean and every run) for the adaptive controllers."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"constant_phi": "tab:blue", "dnn_phi": "tab:red"}
    fig, axes = plt.subplots(1, len(by_setting), figsize=(6.2 * len(by_setting), 3.6), sharey=True, squeeze=False)
    for ax, (setting, trajs) in zip(axes[0], by_setting.items()):
        for name in ("constant_phi", "dnn_phi"):
            sig = np.linalg.svd(np.asarray(B)[None, None] + trajs[name].phi_theta, compute_uv=False)[..., -1]
            t = np.arange(sig.shape[1]) * dt
            for srun in sig:
                ax.plot(t, srun, color=colours[name], lw=0.4, alpha=0.12)
            ax.plot(t, sig.mean(0), color=colours[name], lw=1.8, label=name.replace("_", " "))
        _shade_fault(ax, t[-1], deg)
        ax.set_title(f"fault on, {setting}")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("min singular value of B_n + Phi theta_hat")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    harness.save_figure(fig, path)


def run(seeds, config=None, out_dir="results/mjx_degradation", figures_on=True, verbose=True) -> dict:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    config = DegradationConfig.coerce(config)
    for limits in (config["u_limits"], config.get("box_u_limits")):
        mjx_common.input_limits(limits)         # a bad limit fails here, not after loading or training Phi
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world = floor_world(config["eval"]["dt"])
    base = world.default_params()
    A, B, vp = mjx_common.nominal_model(config["sysid_dir"])
    basis, info = load_dnn(config, print_fn=lambda s: say(s, flush=True))
    f8 = config["figure8"]
    duration = f8["laps"] * f8["period_s"]
    reference, start, n_steps = figure8_reference(config, world.dt)
    e = config["eval"]
    d = config["degradation"]
    fault = configured_fault(config)
    runs = [("degraded", fault, config["u_limits"])]
    if config["with_nominal"]:
        runs.append(("nominal", no_degradation(), config["u_limits"]))
    if config.get("box_u_limits") is not None and config["box_u_limits"] != config["u_limits"]:
        runs.append(("degraded_box_limits", fault, config["box_u_limits"]))
    randomize, ranges = mjx_common.randomization(e["friction_jitter"], e["randomization"], world)
    make_ref = harness.fixed_reference(reference)
    params = mjx_common.seed_params(base, start, e["init_noise"]).replace(randomization=ranges)
    scenarios, fault_trajs, box_trajs, plant = {}, {}, {}, {}
    extra = tuple(config.get("controllers", ()))
    stats_b = (mjx_common.basis_statistics(config["slopes_config"], basis, info, B)
               if any(n in paper_gains.NEVER_WORSE for n in extra) else None)
    on_masks = fault_masks(world, params.replace(degradation=fault), randomize, seeds, n_steps)
    for scen, deg, limits in runs:
        with_extra = scen in config.get("extra_runs", ("degraded",))
        names = CONTROLLERS + (extra if with_extra else ())
        controllers = mjx_common.controllers(config, A, B, world.dt, names, basis, info, u_limits=limits,
                                             stats=stats_b)

        def stats_fn(name, traj, scen=scen, deg=deg, controllers=controllers):
            out = mjx_common.mjx_statistics(traj, world.dt, B=B, world=world, degradation=deg,
                                            box=config.get("box_u_limits"))
            if scen == "degraded" and name == "pd":
                plant.update(fault_plant_fit(world, traj, deg, on=on_masks))
            if scen == "degraded" and name != "pd" and "on" in plant and name in controllers:
                out["theta_to_faulted_plant"] = theta_needed(traj, plant["on"]["dB"], controllers[name].theta0)
            return out

        stats, trajs = harness.evaluate(world, params.replace(degradation=deg), controllers, make_ref, seeds, n_steps,
                                        randomize=randomize, stats_fn=stats_fn, label=scen, say=say,
                                        metric="position_rmse")
        if with_extra and deg is fault and config.get("oracles") and {"on", "off"} <= set(plant):
            from magic_jax.basis import feature_linear_from_matrices

            ow = FaultOracleWorld(world)
            oracle = feature_linear_from_matrices(jnp.asarray([plant["off"]["dB"], plant["on"]["dB"]], jnp.float32))
            ocs = mjx_common.controllers(config, A, B, world.dt, tuple(config["oracles"]), u_limits=limits,
                                         oracle_basis=oracle)
            ostats, otrajs = harness.evaluate(ow, params.replace(degradation=deg), ocs, make_ref, seeds, n_steps,
                                              randomize=randomize, stats_fn=stats_fn, label=f"{scen} (ceiling)",
                                              say=say, metric="position_rmse")
            stats.update(ostats)
            trajs.update(otrajs)
        if scen == "degraded":
            fault_trajs = trajs
        elif scen == "degraded_box_limits":
            box_trajs = trajs
        pd = stats["pd"]["position_rmse"]["mean"]
        boot = {k: {stat: mjx_common.bootstrap_reduction(stats["pd"]["position_rmse_per_run"],
                                                          stats[k]["position_rmse_per_run"], fn)
                    for stat, fn in (("mean", np.mean), ("median", np.median))}
                for k in ("constant_phi", "dnn_phi")} if len(seeds) > 1 else {}
        scenarios[scen] = {"controllers": stats, "u_limits": limits, "fault": scen != "nominal",
                           "position_rmse_improvement_pct_vs_pd": {
                               k: 100.0 * (pd - stats[k]["position_rmse"]["mean"]) / pd
                               for k in ("constant_phi", "dnn_phi")},
                           "improvement_vs_pd_bootstrap_95": boot}
        if len(seeds) > 1:
            per_run = {k: v["position_rmse_per_run"] for k, v in stats.items()}
            scenarios[scen]["reductions_vs_pd"] = harness.reductions_with_ceiling(per_run, "pd", "oracle_phi")
            scenarios[scen]["reductions_vs_constant"] = harness.reductions_with_ceiling(per_run, "constant_phi",
                                                                                        "oracle_phi")
    for fit in plant.values():
        fit["B_singular_values"] = np.linalg.svd(np.asarray(B) + np.asarray(fit["dB"]), compute_uv=False).tolist()
    scenarios["degraded"]["plant_fit_from_pd"] = plant
    scenarios["degraded"]["paper"] = {"position_rmse": PAPER_RMSE, "improvement_pct_vs_pd": PAPER_IMPROVEMENT_PCT}
    cfg_out = dict(config.to_dict(), sysid={"k1": vp.k1, "tau_v": vp.tau_v, "k2": vp.k2, "tau_omega": vp.tau_omega},
                   checkpoint_step=int(info["step"]), duration_s=duration, n_steps=n_steps,
                   B_n=np.asarray(B).tolist())
    summary = summary_dict("mjx_degradation", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    harness.attach_sensitivity(summary, out_dir, "sensitivity_mjx_degradation")
    write_summary(out_dir, summary)
    if figures_on:
        figures(fault_trajs, world.dt, d, out_dir, len(seeds))
        mjx_common.spread_figure({k: v for k, v in fault_trajs.items() if k in CONTROLLERS}, world.dt,
                                 os.path.join(out_dir, "spread.png"),
                                 f"MJX track degradation: every run ({len(seeds)} per controller) and per-run RMSE")
        if box_trajs:
            sigma_figure({_limits_text(config["u_limits"], short=True): fault_trajs,
                          _limits_text(config["box_u_limits"], short=True): box_trajs}, B, world.dt, d,
                         os.path.join(out_dir, "sigma_min.png"))
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    say(metrics_table(scenarios["degraded"]["controllers"], metrics=("position_rmse", "velocity_rmse")))
    return summary


def _limits_text(limits, short=False) -> str:
    if limits is None:
        return "no controller-side clip" if short else \
            "no controller-side limit (the vehicle's actuators limit the track speeds)"
    lo, hi = (np.asarray(x) for x in mjx_common.input_limits(limits))
    if short:
        return f"box |u_v| <= {hi[0]:g}, |u_omega| <= {hi[1]:g}" if np.allclose(lo, -hi) else f"box {limits}"
    return (f"controller-side box u_v in [{lo[0]:g}, {hi[0]:g}] m/s, u_omega in [{lo[1]:g}, {hi[1]:g}] rad/s")


def _fmt_matrix(M) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{x:.2f}" for x in row) + "]" for row in M) + "]"


def report_markdown(summary: dict) -> str:
    cfg, sc = summary["config"], summary["scenarios"]
    deg = sc["degraded"]
    nominal = "nominal" in sc
    rows = ["| controller | position RMSE with fault, ours [m] (mean +- std) | improvement vs PD, ours | paper RMSE [m] "
            "| paper improvement |" + (" without fault, ours [m] |" if nominal else ""),
            "|---|---|---|---|---|" + ("---|" if nominal else "")]
    for name in CONTROLLERS:
        r = deg["controllers"][name]["position_rmse"]
        imp = deg["position_rmse_improvement_pct_vs_pd"].get(name)
        pimp = PAPER_IMPROVEMENT_PCT.get(name)
        b = (deg.get("improvement_vs_pd_bootstrap_95") or {}).get(name, {}).get("mean")
        if imp is not None and b:
            imp_txt = f"{imp:.0f} % (95 % bootstrap {b['ci95'][0]:.0f} to {b['ci95'][1]:.0f} %)"
        else:
            imp_txt = "-" if imp is None else f"{imp:.0f} %"
        row = (f"| {name} | {r['mean']:.3f} +- {r['std']:.3f}, median {r['median']:.3f} [{r['p25']:.3f}, "
               f"{r['p75']:.3f}] | {imp_txt} | "
               f"{PAPER_RMSE[name]:.3f} | {'-' if pimp is None else f'{pimp:.0f} %'} |")
        if nominal:
            n = sc["nominal"]["controllers"][name]["position_rmse"]
            row += f" {n['mean']:.3f} +- {n['std']:.3f} |"
        rows.append(row)
    n_total = summary["n_seeds"] * cfg["n_steps"]
    box = cfg.get("box_u_limits")
    fault_scens = [k for k in ("degraded", "degraded_box_limits") if k in sc]
    diag = ["| setting | controller | position RMSE [m] (mean +- std) | min singular value of B_n + Phi theta_hat "
            "(median [p25, p75] over runs) | steps with the singular-value floor active | steps clipped by the "
            "controller | steps beyond the track-speed limit | max abs u_v, u_omega |"
            + (f" steps outside the box {box} |" if box is not None else ""),
            "|---|---|---|---|---|---|---|---|" + ("---|" if box is not None else "")]
    for scen in fault_scens:
        for name in CONTROLLERS:
            c = sc[scen]["controllers"][name]
            r, sg = c["position_rmse"], c.get("min_sigma_B_hat")
            sg_txt = "-" if sg is None else f"{sg['median']:.2f} [{sg['p25']:.2f}, {sg['p75']:.2f}]"
            mu = c.get("max_abs_u")
            diag.append(f"| {_limits_text(sc[scen]['u_limits'], short=True)} | {name} | {r['mean']:.3f} +- "
                        f"{r['std']:.3f} | {sg_txt} | {c['singular_steps']} | {c['saturated_steps']} | "
                        f"{c.get('track_limit_steps', '-')} | "
                        f"{'-' if mu is None else f'{mu[0]:.2f}, {mu[1]:.2f}'} |"
                        + (f" {c.get('steps_outside_box', '-')} |" if box is not None else ""))
    diag.append(f"\nEach count is out of {n_total} control steps ({summary['n_seeds']} runs x {cfg['n_steps']}).")
    notes = []
    plant = deg.get("plant_fit_from_pd", {})
    period, duty = cfg["degradation"]["period_s"], cfg["degradation"]["duty"]
    if "on" in plant and "off" in plant:
        notes.append(
            f"- **The faulted plant** (least squares of the PD runs' residuals, y = dB u): with the fault on, "
            f"B_n + dB = {_fmt_matrix(np.asarray(cfg['B_n']) + np.asarray(plant['on']['dB']))} (singular values "
            f"{', '.join(f'{x:.2f}' for x in plant['on']['B_singular_values'])}); with it off "
            f"{_fmt_matrix(np.asarray(cfg['B_n']) + np.asarray(plant['off']['dB']))} (singular values "
            f"{', '.join(f'{x:.2f}' for x in plant['off']['B_singular_values'])}). The fault is on for "
            f"{duty * period:g} s of every {period:g} s.")
    for name in ("constant_phi", "dnn_phi"):
        need = deg["controllers"][name].get("theta_to_faulted_plant")
        if need is not None:
            s_phi = deg["controllers"][name]["phi_singular_values_median"]
            notes.append(
                f"- **{name}**: Phi's singular values (as an (n m) x n_theta matrix, median over runs and steps) "
                f"{', '.join(f'{x:.3g}' for x in s_phi)}. Reaching the faulted plant needs |theta - theta_0| = "
                f"{need['needed_median']:.3g} (median over steps; relative fit residual "
                f"{need['fit_residual_median']:.2g}); |theta_hat - theta_0| reached at most "
                f"{need['moved_max']:.3g}.")
    pd_rmse = {scen: sc[scen]["controllers"]["pd"]["position_rmse"]["mean"] for scen in fault_scens}
    for scen in fault_scens:
        for name in ("constant_phi", "dnn_phi"):
            c = sc[scen]["controllers"][name]
            if c["position_rmse"]["mean"] <= 3.0 * pd_rmse[scen]:
                continue
            text = (f"- **{name} loses control under the fault with a {_limits_text(sc[scen]['u_limits'])}**: "
                    f"position RMSE {c['position_rmse']['mean']:.2f} m against PD's {pd_rmse[scen]:.3f} m; u was "
                    f"clipped in {100 * c['saturated_steps'] / n_total:.0f} % of the steps and the smallest singular "
                    f"value of B_n + Phi theta_hat reached {c['min_sigma_B_hat']['median']:.2f} (median over runs).")
            other = "degraded" if scen == "degraded_box_limits" else None
            if other in sc:
                o = sc[other]["controllers"][name]
                if o["position_rmse"]["mean"] <= 3.0 * pd_rmse[other]:
                    text += (f" Without the box the same controller reaches {o['position_rmse']['mean']:.3f} m; "
                             f"there its smallest singular value dips to {o['min_sigma_B_hat']['median']:.2f}, it "
                             f"asks for u outside the box in {o.get('steps_outside_box', '-')} steps (max |u_v| "
                             f"{o['max_abs_u'][0]:.2f}, |u_omega| {o['max_abs_u'][1]:.2f}), and the actuators clamp "
                             f"{o['track_limit_steps']} steps; with the box those steps are clipped in the "
                             f"controller and the loop does not recover (sigma_min.png).")
            notes.append(text + " Reported as measured; no gain was tuned.")
    if nominal:
        nom = {k: sc["nominal"]["controllers"][k]["position_rmse"]["mean"] for k in CONTROLLERS}
        if nom["dnn_phi"] > nom["pd"]:
            notes.append(f"- Without the fault the slopes-trained DNN Phi is worse than PD ({nom['dnn_phi']:.3f} vs "
                         f"{nom['pd']:.3f} m), likely because its features on concrete lie outside its training data "
                         f"and its theta_0 is the slopes' best fit.")
    f8 = cfg["figure8"]
    return "\n".join([
        "# Track degradation (tab:tracking_error_fault) in MuJoCo/MJX, ours beside the paper", "",
        f"{summary['n_seeds']} runs per controller ({harness.seed_text(summary['seeds'])}; rerun with `make eval-mjx "
        f"SEED_LIST=...`); figure 8 of {2 * f8['size']} m x {f8['size']} m, period "
        f"{f8['period_s']} s, {f8['laps']} laps on flat concrete; right track's commanded speed -"
        f"{cfg['degradation']['factor'] * 100:.0f} % on a {period} s step function, "
        f"downstream of the controller; gains of tab:control_coeffs_slopes; {_limits_text(cfg['u_limits'])}; "
        f"DNN Phi from the slopes experiment (checkpoint step {cfg['checkpoint_step']}), not retrained. Device "
        f"{summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        *rows, "",
        *_never_worse_text(summary),
        "## Input limits and diagnostics", "",
        *diag, "",
        *notes, *([""] if notes else []),
        "![tracking error](tracking_error.png) ![paths](paths.png) ![spread](spread.png)", "",
        *(["![smallest singular value of the estimated control matrix](sigma_min.png)", ""]
          if "degraded_box_limits" in sc else []),
        *harness.sensitivity_lines(summary, "sensitivity_mjx_degradation",
                                   "python -m experiments sensitivity --set target=mjx_degradation"),
        "## What differs from the paper", "",
        "- The paper's figure-8 size and speed, its GVR-Bot gains for this experiment and its input limits are not "
        "given: ours are in the config. The vehicle is our MJCF, not the GVR-Bot; only the fault (70 %, 3 s, right "
        "track, downstream of the controller) is the paper's.",
        f"- {summary['n_seeds']} simulated runs instead of hardware runs. They differ by start pose noise, floor "
        f"friction +-{cfg['eval']['friction_jitter'][0]:g}, and the per-seed randomisation of envs.mjx_randomization "
        f"({mjx_slopes._randomization_text(cfg['eval']['randomization'])}). The RMSE is of the measured pose, as on "
        "hardware.",
        ""])


_RUN_TITLES = {"degraded": "with the fault", "nominal": "without the fault",
               "degraded_box_limits": "with the fault and the controller-side box"}


def _never_worse_text(summary: dict) -> list:
    """The rows that are not in the paper, per run (with the fault, without it, with the box): reductions against
    PD and constant Phi, intervals and the ceiling (in the faulted runs)."""
    sc = summary["scenarios"]
    lines = []
    for scen, title in _RUN_TITLES.items():
        run = sc.get(scen, {})
        if not run.get("reductions_vs_pd") or set(run["controllers"]) <= set(CONTROLLERS):
            continue                 # only the paper's rows ran here
        st = run["controllers"]
        worst = {k: max(v["position_rmse_per_run"]) for k, v in st.items()}
        first = not lines
        lines += [f"## Ceiling and the controllers that are not in the paper ({title})", ""]
        if first:                    # what the rows are, once, before the first section
            lines += ["`oracle_phi` is the ceiling (faulted runs only): a basis that knows the fault state (one-hot "
                      "[off, on] of each run's own fault clock) with dB per state fitted by least squares from the PD "
                      "runs with the fault, theta_0 exact (`oracle_phi_theta0_zero`: theta_0 = 0). "
                      "`constant_phi_proj`, `dnn_phi_aug`, `dnn_phi_white` and the `_proj` rows are ours "
                      "(docs/choices.md). Position-RMSE reductions over the runs with paired bootstrap 95 % intervals.",
                      ""]
        lines += ["Against PD:", "", harness.reductions_table(run["reductions_vs_pd"], "PD"), "",
                  "Against constant Phi:", "", harness.reductions_table(run["reductions_vs_constant"]), "",
                  "Worst run's position RMSE: " + ", ".join(f"{k} {v:.3f} m" for k, v in worst.items()), "",
                  "Phi's singular values (as an (n m) x n_theta matrix, median over runs and steps): " + "; ".join(
                      f"{k} {', '.join(f'{x:.3g}' for x in v['phi_singular_values_median'])}" for k, v in st.items()
                      if k.startswith("dnn_phi") and "phi_singular_values_median" in v), ""]
    return lines


def main(argv=None):
    """``python -m experiments.mjx_degradation ...`` is ``python -m experiments mjx_degradation ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["mjx_degradation", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
