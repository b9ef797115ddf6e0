"""System identification of the MJX tracked vehicle on the nominal terrain (`eq:dynamicsAB`).

Runs step responses in MJX on flat concrete (forward steps in u_v, yaw steps in u_omega, from rest, all in
one vmapped rollout), fits k1, tau_v, k2, tau_omega with `magic_jax.sysid`, and writes

    results/sysid/sysid.json          fit (LS and Gauss-Newton), per-step steady-state gains, config, versions
    results/sysid/report.md           the fit table
    results/sysid/step_responses.png  data vs fitted first-order model

The Gauss-Newton fit becomes A_n, B_n for the controllers of the MJX experiments (`load_or_identify`).

    python -m experiments sysid_mjx [--out results/sysid]
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.mjx_scenes import flat_scene
from envs.mjx_tracked import MjxTrackedWorld
from experiments.config import Config
from experiments.harness import save_figure
from magic_jax import report
from magic_jax.dataset import OpenLoopInputs, drive
from magic_jax.interfaces import ConstantNominal
from magic_jax.sysid import FirstOrderFit, VehicleFit, fit_vehicle
from magic_jax.vehicle import VehicleParams

FORWARD_STEPS = (0.25, 0.5, 0.75, 1.0)   # [m/s] u_v amplitudes
YAW_STEPS = (0.5, 1.0, 2.0, 3.0)         # [rad/s] u_omega amplitudes
PRE, HOLD = 5, 80                        # control steps at rest before the step, and after it (4 s)
DEFAULT_OUT = os.path.join("results", "sysid")


def step_inputs() -> np.ndarray:
    """(8, PRE + HOLD, 2): forward steps then yaw steps."""
    n = len(FORWARD_STEPS) + len(YAW_STEPS)
    u = np.zeros((n, PRE + HOLD, 2), np.float32)
    for i, a in enumerate(FORWARD_STEPS):
        u[i, PRE:, 0] = a
    for j, a in enumerate(YAW_STEPS):
        u[len(FORWARD_STEPS) + j, PRE:, 1] = a
    return u


def run_step_responses(world: MjxTrackedWorld | None = None, params=None):
    """Measured v (E, T+1, 2) for the inputs u (E, T, 2) of `step_inputs`, nominal terrain.

    The step inputs go through the project's one driver loop (`magic_jax.dataset.drive` with
    `magic_jax.dataset.OpenLoopInputs`), vmapped over the steps."""
    world = MjxTrackedWorld(flat_scene(terrain_names=("concrete",))) if world is None else world
    params = world.default_params() if params is None else params
    us = jnp.asarray(step_inputs())
    no_model = ConstantNominal(A=jnp.zeros((2, 2)), B=jnp.zeros((2, 2)))   # the model is what sysid finds

    def one(u_seq):
        return drive(world, params, OpenLoopInputs(u_seq), jax.random.PRNGKey(0), u_seq.shape[0], no_model).v

    v = np.asarray(jax.jit(jax.vmap(one))(us))
    return world, np.asarray(us), v


def identify(world: MjxTrackedWorld | None = None, params=None, method: str = "gn"):
    """(VehicleFit, details) from the step responses; details holds the data and per-step gains."""
    world, u, v = run_step_responses(world, params)
    nf = len(FORWARD_STEPS)
    fit = fit_vehicle(v[:nf, :, 0], u[:nf, :, 0], v[nf:, :, 1], u[nf:, :, 1], world.dt, method=method)
    steady = v[:, -20:].mean(axis=1)          # last second
    gains = {"forward": [float(steady[i, 0] / a) for i, a in enumerate(FORWARD_STEPS)],
             "yaw": [float(steady[nf + j, 1] / a) for j, a in enumerate(YAW_STEPS)]}
    return fit, {"u": u, "v": v, "dt": world.dt, "steady_state_gain_per_step": gains}


def _fit_from_dict(d: dict) -> FirstOrderFit:
    return FirstOrderFit(**{k: d[k] for k in ("gain", "tau", "rmse", "r2", "n_samples")})


def load_or_identify(out_dir: str = DEFAULT_OUT) -> VehicleParams:
    """The identified VehicleParams (Gauss-Newton fit), from sysid.json if present, else by running sysid."""
    path = os.path.join(out_dir, "sysid.json")
    if os.path.exists(path):
        with open(path) as f:
            g = json.load(f)["fit"]["gn"]
        return VehicleFit(forward=_fit_from_dict(g["forward"]), yaw=_fit_from_dict(g["yaw"])).vehicle_params()
    return main_identify(out_dir=out_dir)["fit_gn"].vehicle_params()


def _figure(details: dict, fit: VehicleFit, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from magic_jax.sysid import simulate_first_order

    u, v, dt = details["u"], details["v"], details["dt"]
    nf = len(FORWARD_STEPS)
    t = np.arange(v.shape[1]) * dt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, rows, ch, f, label in ((axes[0], range(nf), 0, fit.forward, "v_x^B [m/s]"),
                                   (axes[1], range(nf, len(u)), 1, fit.yaw, "omega [rad/s]")):
        for i in rows:
            model = np.asarray(simulate_first_order(f.gain, f.tau, u[i, :, ch], dt, v[i, 0, ch]))
            ax.plot(t, u[i, :, ch].tolist() + [u[i, -1, ch]], color="0.7", lw=0.8, drawstyle="steps-post")
            ax.plot(t, v[i, :, ch], lw=1.5)
            ax.plot(t, model, "k--", lw=1.0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(label)
        ax.set_title(f"gain {f.gain:.3f}, tau {f.tau:.3f} s, R2 {f.r2:.3f}")
    axes[0].plot([], [], "k--", label="fitted first-order model")
    axes[0].plot([], [], color="0.7", label="command")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main_identify(out_dir: str = DEFAULT_OUT) -> dict:
    t0 = time.time()
    fit_gn, details = identify(method="gn")
    nf = len(FORWARD_STEPS)
    u, v, dt = details["u"], details["v"], details["dt"]
    fit_ls = fit_vehicle(v[:nf, :, 0], u[:nf, :, 0], v[nf:, :, 1], u[nf:, :, 1], dt, method="ls")
    wall = time.time() - t0
    os.makedirs(out_dir, exist_ok=True)
    out = {
        "experiment": "sysid_mjx",
        "device": report.device_description(),
        "versions": report.versions(),
        "config": {"scene": "flat", "terrain": "concrete", "dt": dt, "forward_steps": FORWARD_STEPS,
                   "yaw_steps": YAW_STEPS, "rest_steps": PRE, "hold_steps": HOLD},
        "fit": {"gn": fit_gn.as_dict(), "ls": fit_ls.as_dict()},
        "steady_state_gain_per_step": details["steady_state_gain_per_step"],
        "wall_time_s": wall,
    }
    report.atomic_write_text(os.path.join(out_dir, "sysid.json"), json.dumps(out, indent=2) + "\n")
    g = details["steady_state_gain_per_step"]
    lines = [
        "# System identification of the MJX tracked vehicle (`eq:dynamicsAB`)",
        "",
        "Step responses from rest on flat concrete (the nominal terrain), 20 Hz, 4 s per step; forward steps "
        f"u_v = {FORWARD_STEPS} m/s, yaw steps u_omega = {YAW_STEPS} rad/s; one first-order model per channel "
        "fitted to all its steps at once.",
        "",
        "| parameter | least squares (equation error) | Gauss-Newton (output error) |",
        "|---|---|---|",
        f"| k1 | {fit_ls.forward.gain:.4f} | {fit_gn.forward.gain:.4f} |",
        f"| tau_v [s] | {fit_ls.forward.tau:.4f} | {fit_gn.forward.tau:.4f} |",
        f"| k2 | {fit_ls.yaw.gain:.4f} | {fit_gn.yaw.gain:.4f} |",
        f"| tau_omega [s] | {fit_ls.yaw.tau:.4f} | {fit_gn.yaw.tau:.4f} |",
        f"| forward fit R2 / RMSE | {fit_ls.forward.r2:.4f} / {fit_ls.forward.rmse:.4f} m/s | "
        f"{fit_gn.forward.r2:.4f} / {fit_gn.forward.rmse:.4f} m/s |",
        f"| yaw fit R2 / RMSE | {fit_ls.yaw.r2:.4f} / {fit_ls.yaw.rmse:.4f} rad/s | "
        f"{fit_gn.yaw.r2:.4f} / {fit_gn.yaw.rmse:.4f} rad/s |",
        "",
        "Steady-state gain of each step (last second): forward "
        + ", ".join(f"{a} m/s: {x:.3f}" for a, x in zip(FORWARD_STEPS, g["forward"]))
        + "; yaw " + ", ".join(f"{a} rad/s: {x:.3f}" for a, x in zip(YAW_STEPS, g["yaw"])) + ".",
        "",
        "Both channels are close to first order: the command filter (tau 0.25 s in the MJCF) dominates, "
        "then the stiff speed servo. k1 < 1 is servo droop against the motion resistance plus wheel "
        "sinkage (a smaller rolling radius); k2 ~ 0.55 is skid-steer scrubbing (the tracks slip sideways "
        "to turn, so the body turns slower than (v_r - v_l) / b). Yaw gain spread over amplitudes: "
        f"{min(g['yaw']):.3f} to {max(g['yaw']):.3f}; forward: {min(g['forward']):.3f} to "
        f"{max(g['forward']):.3f}.",
        "",
        f"The Gauss-Newton fit is what the MJX experiments use as A_n, B_n. Wall time {wall:.1f} s on "
        f"{out['device']}.",
        "",
        "![step responses](step_responses.png)",
        "",
    ]
    report.atomic_write_text(os.path.join(out_dir, "report.md"), "\n".join(lines))
    _figure(details, fit_gn, os.path.join(out_dir, "step_responses.png"))
    print(json.dumps({"k1": fit_gn.forward.gain, "tau_v": fit_gn.forward.tau, "k2": fit_gn.yaw.gain,
                      "tau_omega": fit_gn.yaw.tau, "r2_forward": fit_gn.forward.r2, "r2_yaw": fit_gn.yaw.r2}))
    return {"fit_gn": fit_gn, "fit_ls": fit_ls, "summary": out}


@dataclasses.dataclass(frozen=True)
class SysidConfig(Config):
    out: str = DEFAULT_OUT   # results folder


def default_config() -> SysidConfig:
    return SysidConfig()


def run(config: SysidConfig) -> dict:
    """`experiments.cli` entry: identify and write the results to ``config["out"]``."""
    return main_identify(config["out"])


def main(argv=None):
    """``python -m experiments.sysid_mjx ...`` is ``python -m experiments sysid_mjx ...`` (`experiments.cli`)."""
    from experiments.cli import main as cli_main

    return cli_main(["sysid_mjx", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
