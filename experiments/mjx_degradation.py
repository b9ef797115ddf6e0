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
runs are repeated with a controller-side box |u_v| <= 1 m/s, |u_omega| <= 3 rad/s (``box_u_limits``), under
which constant Phi loses control: its estimate of the switching plant passes close to singular, asks for more
than 3 rad/s, is clipped, and the position error grows to metres. The report gives both.

    python -m experiments.mjx_degradation [--seeds 40] [--out results/mjx_degradation]
"""
from __future__ import annotations

import argparse
import copy
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld, no_degradation, paper_degradation
from experiments import mjx_slopes
from experiments.cli import add_seed_args, seeds_from_args
from magic_jax.reference import PositionReference, figure8_trajectory
from magic_jax.report import atomic_write_text, metrics_table, summary_dict, write_summary

PAPER_RMSE = {"pd": 0.102, "constant_phi": 0.079, "dnn_phi": 0.070}   # tab:tracking_error_fault
PAPER_IMPROVEMENT_PCT = {"constant_phi": 23.0, "dnn_phi": 31.0}
CONTROLLERS = ("pd", "constant_phi", "dnn_phi")


def default_config() -> dict:
    slopes = mjx_slopes.default_config()
    return {
        "slopes_config": slopes,          # where the DNN comes from (trained there if missing)
        "figure8": {"center": [0.0, 0.0], "size": 2.0, "period_s": 30.0, "laps": 2},
        "degradation": {"factor": 0.7, "period_s": 3.0, "duty": 0.5},
        "eval": {"init_noise": [0.05, 0.05, 0.03], "friction_jitter": [0.05]},
        "gains": dict(slopes["gains"]),
        "u_limits": slopes["u_limits"],   # None: no controller-side clip; the vehicle's actuators limit it
        # Sensitivity: the same faulted runs with a controller-side box on (u_v, u_omega) (None to skip).
        "box_u_limits": [[-1.0, -3.0], [1.0, 3.0]],
        "adaptation": dict(slopes["adaptation"]),
        "sysid_dir": slopes["sysid_dir"],
        "with_nominal": True,             # also run every controller without the fault
    }


def load_dnn(config: dict, print_fn=print):
    """The slopes-trained basis (training it on the slopes first if no checkpoint exists)."""
    sc = config["slopes_config"]
    from magic_jax.checkpoint import load_basis

    if os.path.exists(os.path.join(sc["checkpoint"], "sidecar.json")):
        return load_basis(sc["checkpoint"])
    world, base = mjx_slopes.build_world(sc)
    A, B, _ = mjx_slopes.nominal_model(sc)
    return mjx_slopes.ensure_basis(sc, world, base, A, B, print_fn=print_fn)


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
    fig.savefig(os.path.join(out_dir, "tracking_error.png"), dpi=120)
    plt.close(fig)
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
    fig.savefig(os.path.join(out_dir, "paths.png"), dpi=120)
    plt.close(fig)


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
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def run(seeds, config=None, out_dir="results/mjx_degradation", figures_on=True, verbose=True) -> dict:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    config = copy.deepcopy(default_config() if config is None else config)
    for limits in (config["u_limits"], config.get("box_u_limits")):
        mjx_slopes.input_limits(limits)         # a bad limit fails here, not after loading or training Phi
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.time()
    world = MjxTrackedWorld(flat_scene(terrain_names=("concrete",)))
    base = world.default_params()
    A, B, vp = mjx_slopes.nominal_model(config)
    basis, info = load_dnn(config, print_fn=lambda s: say(s, flush=True))
    f8 = config["figure8"]
    duration = f8["laps"] * f8["period_s"]
    n_steps = int(round(duration / world.dt))
    traj8 = figure8_trajectory(jnp.asarray(f8["center"], jnp.float32), f8["size"], f8["period_s"])
    _, v_d0, _ = traj8.desired(0.0)
    psi0 = float(jnp.arctan2(v_d0[1], v_d0[0]))
    reference = PositionReference(trajectory=traj8, gains=mjx_slopes.position_gains(config))
    e = config["eval"]
    d = config["degradation"]
    fault = paper_degradation().replace(factor=jnp.float32(d["factor"]), period=jnp.float32(d["period_s"]),
                                        duty=jnp.float32(d["duty"]))
    keys = jnp.stack([jax.random.key(int(s)) for s in seeds])
    runs = [("degraded", fault, config["u_limits"])]
    if config["with_nominal"]:
        runs.append(("nominal", no_degradation(), config["u_limits"]))
    if config.get("box_u_limits") is not None:
        runs.append(("degraded_box_limits", fault, config["box_u_limits"]))
    scenarios, fault_trajs, box_trajs = {}, {}, {}
    for scen, deg, limits in runs:
        controllers = mjx_slopes.make_controllers(dict(config, u_limits=limits), A, B, world.dt, basis, info)
        params_b = mjx_slopes.seed_world_params(world, base.replace(degradation=deg), seeds,
                                                [f8["center"][0], f8["center"][1], psi0], e["init_noise"],
                                                e["friction_jitter"])
        stats = {}
        for name in CONTROLLERS:
            tc = time.time()
            traj = mjx_slopes.closed_loop(world, params_b, controllers[name], reference, keys, n_steps)
            stats[name] = mjx_slopes._stats(traj, world.dt, B=B, world=world)
            if scen == "degraded":
                fault_trajs[name] = traj
            elif scen == "degraded_box_limits":
                box_trajs[name] = traj
            say(f"  {scen:19s} {name:14s} {time.time() - tc:6.1f} s  position RMSE mean "
                f"{stats[name]['position_rmse']['mean']:.4f} m", flush=True)
        pd = stats["pd"]["position_rmse"]["mean"]
        scenarios[scen] = {"controllers": stats, "u_limits": limits, "fault": scen != "nominal",
                           "position_rmse_improvement_pct_vs_pd": {
                               k: 100.0 * (pd - stats[k]["position_rmse"]["mean"]) / pd
                               for k in ("constant_phi", "dnn_phi")}}
    scenarios["degraded"]["paper"] = {"position_rmse": PAPER_RMSE, "improvement_pct_vs_pd": PAPER_IMPROVEMENT_PCT}
    cfg_out = dict(config, sysid={"k1": vp.k1, "tau_v": vp.tau_v, "k2": vp.k2, "tau_omega": vp.tau_omega},
                   checkpoint_step=int(info["step"]), duration_s=duration, n_steps=n_steps)
    summary = summary_dict("mjx_degradation", seeds, cfg_out, scenarios)
    summary["wall_s"] = time.time() - t0
    write_summary(out_dir, summary)
    if figures_on:
        figures(fault_trajs, world.dt, d, out_dir, len(seeds))
        if box_trajs:
            sigma_figure({f"u_limits {config['u_limits']}": fault_trajs,
                          f"u_limits {config['box_u_limits']}": box_trajs}, B, world.dt, d,
                         os.path.join(out_dir, "sigma_min.png"))
    atomic_write_text(os.path.join(out_dir, "report.md"), report_markdown(summary))
    say(metrics_table(scenarios["degraded"]["controllers"], metrics=("position_rmse", "velocity_rmse")))
    return summary


def _limits_text(limits) -> str:
    if limits is None:
        return "no controller-side limit (the vehicle's actuators limit the track speeds)"
    (a, b), (c, d) = limits
    return f"controller-side box u_v in [{a:g}, {c:g}] m/s, u_omega in [{b:g}, {d:g}] rad/s"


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
        row = (f"| {name} | {r['mean']:.3f} +- {r['std']:.3f} | {'-' if imp is None else f'{imp:.0f} %'} | "
               f"{PAPER_RMSE[name]:.3f} | {'-' if pimp is None else f'{pimp:.0f} %'} |")
        if nominal:
            n = sc["nominal"]["controllers"][name]["position_rmse"]
            row += f" {n['mean']:.3f} +- {n['std']:.3f} |"
        rows.append(row)
    n_total = summary["n_seeds"] * cfg["n_steps"]
    diag = ["| setting | controller | position RMSE [m] (mean +- std) | min singular value of B_n + Phi theta_hat "
            "(median [p25, p75] over runs) | steps clipped by the controller | steps beyond the track-speed limit |",
            "|---|---|---|---|---|---|"]
    for scen in [k for k in ("degraded", "degraded_box_limits") if k in sc]:
        for name in CONTROLLERS:
            c = sc[scen]["controllers"][name]
            r, sg = c["position_rmse"], c.get("min_sigma_B_hat")
            sg_txt = "-" if sg is None else f"{sg['median']:.2f} [{sg['p25']:.2f}, {sg['p75']:.2f}]"
            diag.append(f"| {_limits_text(sc[scen]['u_limits'])} | {name} | {r['mean']:.3f} +- {r['std']:.3f} | "
                        f"{sg_txt} | {c['saturated_steps']} of {n_total} | {c.get('track_limit_steps', '-')} of "
                        f"{n_total} |")
    notes = []
    for scen in [k for k in ("degraded", "degraded_box_limits") if k in sc]:
        for name in CONTROLLERS:
            c = sc[scen]["controllers"][name]
            if scen == "degraded" and name == "dnn_phi":
                s_dnn = c["phi_singular_values_median"]
                notes.append(
                    f"- **Why DNN Phi adapts little to the fault**: on concrete the slopes-trained basis, as an "
                    f"(n m) x n_theta matrix, has singular values {', '.join(f'{x:.3g}' for x in s_dnn)} (median "
                    f"over runs and steps; constant Phi's are all 1). B_hat moves by Phi times the change of "
                    f"theta_hat, so in its weak directions the DNN moves B_hat orders of magnitude more slowly "
                    f"than the constant basis, and the fault's cross-coupling needs exactly such directions.")
            if c["saturated_steps"] > 0.1 * n_total or c["position_rmse"]["mean"] > 1.0:
                notes.append(
                    f"- **{name} loses control under the fault with a {_limits_text(sc[scen]['u_limits'])}**: "
                    f"position RMSE {c['position_rmse']['mean']:.2f} m, u clipped in "
                    f"{100 * c['saturated_steps'] / n_total:.0f} % of the steps. The plant switches every 1.5 s "
                    f"between B_n and a faulted B with a much weaker second singular value; the "
                    f"constant-Phi estimate lags the switching and passes close to singular even without a limit "
                    f"(sigma_min.png), where `eq:main_controller` asks for |u_omega| beyond 3 rad/s. Without the "
                    f"box the vehicle's own track-speed limit clips those few steps and the estimate recovers; with "
                    f"the box, u is clipped, the loop loses authority, the position error grows to metres and "
                    f"B_n + Phi theta_hat stays near singular. Reported as measured; no gain was tuned.")
    if nominal:
        nom = {k: sc["nominal"]["controllers"][k]["position_rmse"]["mean"] for k in CONTROLLERS}
        if nom["dnn_phi"] > nom["pd"]:
            notes.append(f"- Without the fault the slopes-trained DNN Phi is worse than PD ({nom['dnn_phi']:.3f} vs "
                         f"{nom['pd']:.3f} m): its features on concrete lie outside its training data and its "
                         f"theta_0 is the slopes' best fit.")
    f8 = cfg["figure8"]
    return "\n".join([
        "# Track degradation (tab:tracking_error_fault) in MuJoCo/MJX, ours beside the paper", "",
        f"{summary['n_seeds']} runs per controller; figure 8 of {2 * f8['size']} m x {f8['size']} m, period "
        f"{f8['period_s']} s, {f8['laps']} laps on flat concrete; right track's commanded speed -"
        f"{cfg['degradation']['factor'] * 100:.0f} % on a {cfg['degradation']['period_s']} s step function, "
        f"downstream of the controller; gains of tab:control_coeffs_slopes; {_limits_text(cfg['u_limits'])}; "
        f"DNN Phi from the slopes experiment (checkpoint step {cfg['checkpoint_step']}), not retrained. Device "
        f"{summary['device']}, wall {summary['wall_s']:.0f} s.", "",
        *rows, "",
        "## Input limits, and why constant Phi can fail", "",
        *diag, "",
        *notes, *([""] if notes else []),
        "![tracking error](tracking_error.png) ![paths](paths.png)", "",
        *(["![smallest singular value of the estimated control matrix](sigma_min.png)", ""]
          if "degraded_box_limits" in sc else []),
        "## What differs from the paper", "",
        "- The paper's figure-8 size and speed, its GVR-Bot gains for this experiment and its input limits are not "
        "given: ours are in the config. The vehicle is our MJCF, not the GVR-Bot; only the fault (70 %, 3 s, right "
        "track, downstream of the controller) is the paper's.",
        "- 40 simulated runs (start pose noise, floor friction +-5 %) instead of hardware runs.", ""])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_seed_args(p)
    p.add_argument("--out", default="results/mjx_degradation")
    args = p.parse_args(argv)
    run(seeds_from_args(p, args), out_dir=args.out)


if __name__ == "__main__":
    main()
