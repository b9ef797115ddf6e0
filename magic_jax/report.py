"""Result files in the project's common shape: summary.json (atomic), report.md tables."""
from __future__ import annotations

import json
import os
import platform
import tempfile
from importlib import metadata

import jax

PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "orbax-checkpoint")


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def device_description() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')} x{jax.device_count()} ({platform.processor() or platform.machine()})"


def atomic_write_text(path: str, text: str) -> None:
    """Write text to path via a temporary file in the same folder and a rename."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def summary_dict(experiment: str, seeds, config: dict, scenarios: dict) -> dict:
    """The common shape: {experiment, n_seeds, seeds, device, versions, config, scenarios}.

    ``scenarios`` maps scenario -> {"controllers": {controller: {metric: {median, p25, p75, mean, std}}}}.
    """
    seeds = [int(s) for s in seeds]
    return {"experiment": experiment, "n_seeds": len(seeds), "seeds": seeds, "device": device_description(),
            "versions": versions(), "config": config, "scenarios": scenarios}


def write_summary(out_dir: str, summary: dict) -> str:
    path = os.path.join(out_dir, "summary.json")
    atomic_write_text(path, json.dumps(summary, indent=2, sort_keys=False) + "\n")
    return path


# Units shown in table headers (metrics of `magic_jax.rollout.trajectory_metrics`); others are shown bare.
METRIC_UNITS = {"position_rmse": "m", "velocity_rmse_linear": "m/s", "velocity_rmse_angular": "rad/s",
                "velocity_rmse": "m/s and rad/s combined"}


def metrics_table(controllers: dict, metrics=("cumulative_error", "position_rmse", "velocity_rmse_linear",
                                              "velocity_rmse_angular")) -> str:
    """A markdown table: one row per controller, median [p25, p75] per metric (its unit in the header).

    Where some seeds went non-finite (the controller's ``n_seeds`` / ``n_finite`` / ``diverged_seeds`` of
    `magic_jax.rollout.divergence_record`), a cell says how many seeds it covers and a line under the table
    names the diverged seeds and their first non-finite steps."""
    def label(m):
        return f"{m} [{METRIC_UNITS[m]}]" if m in METRIC_UNITS else m

    def cell(stats, st):
        text = f"{st['median']:.4g} [{st['p25']:.4g}, {st['p75']:.4g}]"
        n, total = st.get("n"), stats.get("n_seeds")
        return text + (f" (n = {n} of {total})" if n is not None and total is not None and n < total else "")

    head = "| controller | " + " | ".join(f"{label(m)} median [p25, p75]" for m in metrics) + " |"
    rule = "|" + "---|" * (len(metrics) + 1)
    rows, notes = [head, rule], []
    for name, stats in controllers.items():
        rows.append(f"| {name} | " + " | ".join(cell(stats, stats[m]) for m in metrics) + " |")
        if stats.get("diverged_seeds"):
            where = ", ".join(f"seed {d['seed']} at step {d['step']}" for d in stats["diverged_seeds"])
            notes.append(f"{name}: {len(stats['diverged_seeds'])} of {stats['n_seeds']} seeds went non-finite "
                         f"({where}); their statistics cover the other {stats['n_finite']}.")
    return "\n".join(rows + ([""] + notes if notes else []))
