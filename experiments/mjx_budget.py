"""Where `make eval-mjx`'s time goes, and the floor under a faster physics engine (issue 14).

    python -m experiments.mjx_budget [--results results] [--log EVAL_MJX_LOG] [--rate-batch 40] [--json]

Reads what `make eval-mjx` wrote under ``--results`` (``mjx_slopes``, ``mjx_degradation``, ``mjx_ackermann`` and
their ``train/`` summaries) and prints one row per experiment:

- ``wall`` and ``compiling``: the experiment's wall clock and compile clock (its summary; with ``--log``, the CLI's
  ``== name: ..., of which compiling ...`` lines, which also time ``sysid_mjx``);
- ``training``: the wall clock of Algorithm 1 in this run, its own compiles included (the train summary's
  ``wall_s_this_run``; ``-`` where the run reused a checkpoint, i.e. the train summary is missing or older than the
  run). It is JAX work on logged windows, so no physics engine changes it, and the same results need the same
  training;
- ``physics steps``: every closed loop the summary reports (each controller row x its seeds x control steps x
  physics substeps) plus the training log's drives (identification and the ceiling's fit drives left out);
- ``C floor``: those physics steps at MuJoCo C's rate (``mujoco.rollout`` on the experiment's own model, one thread
  per core, ``--rate-batch`` worlds, measured now): what the physics alone would cost in C, with no controller,
  no compiling and no Python.

The last row adds training and C floor: a lower bound on `make eval-mjx` with the same training behind MuJoCo C,
or any physics engine no faster than it, on this CPU (identification, compiling, controllers and figures left out).
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import mujoco
import numpy as np

from envs.mjx_constants import control_substeps
from experiments.compile_log import FINISHED
from magic_jax import usable_cores

EXPERIMENTS = ("sysid_mjx", "mjx_slopes", "mjx_degradation", "mjx_ackermann")


def cli_times(log_text: str) -> dict:
    """{experiment: (wall s, compiling s)} from the CLI's end lines (``== name: W s, of which compiling C s``)."""
    out = {}
    for line in log_text.splitlines():
        m = FINISHED.match(line)
        if m:
            out[m.group(1)] = (float(m.group(2)), float(m.group(3)))
    return out


def closed_loops(summary: dict) -> int:
    """Closed-loop runs (one controller on one seed) that a summary reports: every controller row of every
    scenario times the summary's seeds, and the rows of a speed sweep times the sweep's seeds."""
    n = 0
    for scen in summary["scenarios"].values():
        if "controllers" in scen:
            n += len(scen["controllers"]) * int(summary["n_seeds"])
        if "e_perp_rms_by_speed" in scen:
            n += sum(len(rows) for rows in scen["e_perp_rms_by_speed"].values()) * len(scen["seeds"])
    return n


def log_control_steps(name: str, config: dict) -> tuple[int, float]:
    """(control steps, control period) of the drives that an experiment's training log holds ((0, 0.0) where it
    trains on another's log). The slopes' drives run at `mjx_common.TRAIN_DT`, whatever the evaluation's period."""
    if name == "mjx_slopes":
        from experiments.mjx_common import TRAIN_DT
        d = config["data"]
        return int(d["num_drives"]) * int(round(d["drive_s"] / TRAIN_DT)), TRAIN_DT
    if name == "mjx_ackermann":
        return int(config["collect_trajectories"]) * int(config["collect_steps"]), float(config["dt"])
    return 0, 0.0


def training_seconds(results: str, name: str, summary_path: str, summary: dict) -> float | None:
    """Algorithm 1's wall clock in the run that wrote ``summary_path``, or None where that run did not train: no train
    summary (under ``results/name/train`` or the config's ``train_results``), or one written before the run began
    (a checkpoint from an earlier run)."""
    candidates = [os.path.join(results, name, "train", "summary.json")]
    if summary["config"].get("train_results"):
        candidates.append(os.path.join(summary["config"]["train_results"], "summary.json"))
    path = next((c for c in candidates if os.path.exists(c)), None)
    if path is None:
        return None
    started = os.path.getmtime(summary_path) - float(summary.get("wall_s") or 0.0)
    if os.path.getmtime(path) < started - 1.0:
        return None
    with open(path) as f:
        return float(json.load(f)["wall_s_this_run"])


def _model(name: str, config: dict):
    """(MjModel, substeps, reset state, ctrl) of the world an experiment drives, as the experiment builds it."""
    if name == "mjx_ackermann":
        from experiments.mjx_ackermann import MjxAckermannConfig, build_world
        world, params = build_world(MjxAckermannConfig.coerce({k: v for k, v in config.items()
                                                               if k in MjxAckermannConfig.__dataclass_fields__}))
        state = world.reset(params, jax.random.key(0))
        ctrl = np.asarray(world.actuator_targets(np.float32(config["speed"]), np.float32(0.1)), np.float64)
    else:
        from experiments import mjx_common
        from experiments.mjx_degradation import floor_world
        if name == "mjx_slopes":
            world, params = mjx_common.slopes_world(config["scene"], config["eval"]["dt"])
        else:
            world = floor_world(config["eval"]["dt"])
            params = world.default_params()
        state = world.reset(params, jax.random.key(0))
        ctrl = np.repeat(np.array([0.6, 0.9]), world.mj_model.nu // 2)    # a left arc at track speeds 0.6 / 0.9 m/s
    return world.mj_model, world.substeps, state.data, ctrl


def c_rate(model, data0, ctrl, batch: int, steps: int = 400, repeats: int = 3) -> float:
    """Physics steps/s of ``mujoco.rollout`` (C, float64) on ``model``: ``batch`` worlds from the reset state with
    ``ctrl`` held, one thread per core; best of ``repeats`` after a warm-up (`experiments.bench_mjx.rollout_seconds`)."""
    from experiments.bench_mjx import rollout_seconds

    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = np.asarray(data0.qpos, np.float64), np.asarray(data0.qvel, np.float64)
    if model.na:
        d.act[:] = np.asarray(data0.act, np.float64)
    u = np.broadcast_to(np.asarray(ctrl, np.float64), (batch, steps, model.nu)).copy()
    return batch * steps / rollout_seconds(model, d, u, usable_cores(), repeats)


def budget(results: str, log_text: str | None = None, rate_batch: int = 40) -> dict:
    """The rows the module docstring describes, and their total."""
    if not os.path.isdir(results):
        raise ValueError(f"{results!r} is not a directory")
    times = cli_times(log_text) if log_text else {}
    rows = []
    for name in EXPERIMENTS:
        path = os.path.join(results, name, "summary.json")
        if not os.path.exists(path):
            if name in times:     # sysid_mjx writes no summary; an MJX experiment without one did not finish
                rows.append({"experiment": name, "wall_s": times[name][0], "compile_s": times[name][1],
                             "training_s": None, "physics_steps": None, "c_rate": None, "c_floor_s": None,
                             "no_summary": name != "sysid_mjx"})
            continue
        with open(path) as f:
            s = json.load(f)
        try:
            c = s["config"]
            loops = closed_loops(s)
            log_steps, log_dt = log_control_steps(name, c)
            training = training_seconds(results, name, path, s)
            model, substeps, data0, ctrl = _model(name, c)
            steps = loops * int(c["n_steps"]) * substeps + (log_steps * control_substeps(model, log_dt) if log_steps
                                                            else 0)
        except (KeyError, TypeError) as e:
            raise ValueError(f"{path} is not a summary this tool can read (missing {e}); was it written by "
                             f"make eval-mjx of this version?") from None
        rate = c_rate(model, data0, ctrl, rate_batch)
        wall, comp = times.get(name, (s.get("wall_s"), s.get("compile", {}).get("total_s")))
        rows.append({"experiment": name, "wall_s": wall, "compile_s": comp, "training_s": training,
                     "closed_loops": loops, "substeps": substeps, "physics_steps": steps,
                     "c_rate": rate, "c_floor_s": steps / rate})
    if not rows:
        raise ValueError(f"no eval-mjx summary under {results!r} (run make eval-mjx first)")
    total = {k: sum(r[k] or 0.0 for r in rows) for k in ("wall_s", "compile_s", "training_s", "c_floor_s")}
    total["floor_s"] = total["training_s"] + total["c_floor_s"]
    return {"rows": rows, "total": total, "rate_batch": rate_batch, "cores": usable_cores(),
            "load_avg_1m": os.getloadavg()[0]}


def markdown(b: dict) -> str:
    f = lambda x, fmt="{:.1f}": "-" if x is None else fmt.format(x)
    lines = ["| experiment | wall s | compiling s | training s | closed loops | physics steps | C rate (steps/s) "
             "| C floor s |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in b["rows"]:
        lines.append(f"| {r['experiment']} | {f(r['wall_s'])} | {f(r['compile_s'])} | {f(r['training_s'])} | "
                     f"{f(r.get('closed_loops'), '{:d}')} | {f(r['physics_steps'], '{:,}')} | "
                     f"{f(r['c_rate'], '{:,.0f}')} | {f(r['c_floor_s'])} |")
    t = b["total"]
    lines.append(f"| **all** | {f(t['wall_s'])} | {f(t['compile_s'])} | {f(t['training_s'])} | | | | "
                 f"{f(t['c_floor_s'])} |")
    lines += ["", f"Floor under MuJoCo C (or any physics engine no faster) with the same training: training + C "
              f"floor = **{t['floor_s']:.1f} s** (MuJoCo C at {b['rate_batch']} worlds on {b['cores']} threads, "
              f"1-minute load {b['load_avg_1m']:.2f})."]
    unfinished = [r["experiment"] for r in b["rows"] if r.get("no_summary")]
    if unfinished:
        lines.append(f"No summary for {', '.join(unfinished)} (did it finish?): its physics is not in the floor.")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default="results")
    ap.add_argument("--log", default=None, help="the output of make eval-mjx (for the CLI's per-experiment times)")
    ap.add_argument("--rate-batch", type=int, default=40)
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    a = ap.parse_args(argv)
    if a.rate_batch < 1:
        ap.error(f"--rate-batch must be at least 1, got {a.rate_batch}")
    log_text = None
    if a.log:
        if not os.path.isfile(a.log):
            ap.error(f"--log {a.log!r} is not a file")
        with open(a.log) as f:
            log_text = f.read()
    try:
        b = budget(a.results, log_text, a.rate_batch)   # MJX's import notices go to stderr (envs.mjx_import)
    except ValueError as e:
        ap.error(str(e))
    print(json.dumps(b, indent=1) if a.json else markdown(b))


if __name__ == "__main__":
    main()
