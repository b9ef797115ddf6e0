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


SPEED_SETTINGS = ("MAGIC_JAX_SMALL_OPS", "MAGIC_JAX_CPU_DEVICES", "MAGIC_JAX_YNN_FUSIONS", "XLA_FLAGS")


def speed_settings() -> dict:
    """The environment variables that change speed (and, at float32 rounding, results), as this process sees them."""
    return {k: os.environ.get(k) for k in SPEED_SETTINGS}


def device_description() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')} x{jax.device_count()} ({platform.processor() or platform.machine()})"


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and a rename, so a reader sees
    the old file or the whole new one, never a truncated one. A folder that cannot be written (read-only, full
    disk) raises ``OSError`` naming the path and the reason, and leaves no temporary file behind."""
    folder = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)     # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, path)
    except OSError as e:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)
        raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}") from e
    except BaseException:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)
        raise


def check_writable(folder: str, what: str = "results folder") -> None:
    """``ValueError`` naming ``folder`` and the reason unless a file can be created in it (made if missing), so a
    read-only or missing-permission results folder fails before any work rather than after hours of it."""
    try:
        os.makedirs(folder, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-probe-")
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise ValueError(f"{what} {folder!r} is not writable: {e.strerror or e}") from None


def atomic_write_text(path: str, text: str) -> None:
    """Write text to path via a temporary file in the same folder and a rename (`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


# Fields of a summary.json that measure time or name the machine, at any depth: the only ones that may differ
# between two runs of the same command and seeds, or between a run and its resumed twin (`without_timing` drops
# them). "throughput" is the sweep's whole timing block (rates, compute and first-call seconds, chunks computed
# this run, devices); the others are single values (train's history entries carry wall_s and windows_per_s).
TIMING_KEYS = frozenset({"device", "wall_s", "wall_s_this_run", "wall_time_s", "windows_per_s", "throughput",
                         "runtime_s", "ms_per_image", "compile"})

# JAX's compile events (jax.monitoring), summed per process: what `compile_seconds` reports and every summary.json
# records under "compile" (since the last ``compile_seconds(reset=True)``: the CLI resets it per experiment).
_COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowering_s",
                   "/jax/core/compile/backend_compile_duration": "xla_compile_s"}
_compile = {"trace_s": 0.0, "lowering_s": 0.0, "xla_compile_s": 0.0, "xla_compiles": 0, "cache_hits": 0}


def _on_compile_event(event: str, duration: float, **_):
    key = _COMPILE_EVENTS.get(event)
    if key is not None:
        _compile[key] += float(duration)
        if key == "xla_compile_s":
            _compile["xla_compiles"] += 1


def _on_event(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _compile["cache_hits"] += 1


jax.monitoring.register_event_duration_secs_listener(_on_compile_event)
jax.monitoring.register_event_listener(_on_event)


def compile_seconds(reset: bool = False) -> dict:
    """Seconds this process spent tracing, lowering and XLA-compiling (and the number of XLA compiles, and of those
    loaded from JAX's persistent compilation cache) since the last reset, with their sum ``total_s``; ``reset``
    starts the count again after reading it."""
    out = dict(_compile, total_s=_compile["trace_s"] + _compile["lowering_s"] + _compile["xla_compile_s"])
    if reset:
        _compile.update(trace_s=0.0, lowering_s=0.0, xla_compile_s=0.0, xla_compiles=0, cache_hits=0)
    return out


def without_timing(obj, keys=TIMING_KEYS):
    """``obj`` (a JSON-like summary) without the timing and device fields ``keys``, at every depth: what two
    runs of the same command and seeds must agree on byte for byte."""
    if isinstance(obj, dict):
        return {k: without_timing(v, keys) for k, v in obj.items() if k not in keys}
    if isinstance(obj, list):
        return [without_timing(v, keys) for v in obj]
    return obj


def summary_dict(experiment: str, seeds, config: dict, scenarios: dict) -> dict:
    """The common shape: {experiment, n_seeds, seeds, device, versions, config, scenarios}.

    ``scenarios`` maps scenario -> {"controllers": {controller: {metric: {median, p25, p75, mean, std}}}}.
    """
    seeds = [int(s) for s in seeds]
    return {"experiment": experiment, "n_seeds": len(seeds), "seeds": seeds, "device": device_description(),
            "versions": versions(), "config": config, "scenarios": scenarios, "compile": compile_seconds()}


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
