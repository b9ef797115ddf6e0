"""Where one closed loop's compile time goes: trace, lowering and XLA's compile of one `tracked_baseline` loop (as
`magic_jax.rollout.run_monte_carlo` compiles it, the seeds' references drawn beforehand), the
optimised module's size (fusions, while loops), and XLA's own compile stages from a profiler trace.

    python -m experiments.profile_compile [--controller constant_phi_full] [--seeds 40] [--top 12]

Prints one JSON line: seconds per stage, module counts, and the ``--top`` compile events by total time (from the
Perfetto trace `jax.profiler.trace` writes). Nothing is cached: the loop is compiled once, here.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import jax

from experiments import tracked_baseline
from magic_jax import rollout


def perfetto_events(trace_dir: str) -> list:
    """Every event of the (newest) Perfetto trace ``jax.profiler.trace`` wrote under trace_dir."""
    path = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))[-1]
    with gzip.open(path) as f:
        events = json.load(f)
    return events["traceEvents"] if isinstance(events, dict) else events


def compile_events(trace_dir: str) -> dict:
    """{event name: (total seconds, count)} of the complete ("X") events of the Perfetto trace under trace_dir."""
    total, count = collections.defaultdict(float), collections.Counter()
    for e in perfetto_events(trace_dir):
        if e.get("ph") == "X":
            total[e["name"]] += e["dur"] / 1e6
            count[e["name"]] += 1
    return {k: (total[k], count[k]) for k in total}


def profile(controller: str, seeds: int, top: int) -> dict:
    world, wp, controllers, make_reference, n_steps = tracked_baseline.build(tracked_baseline.default_config())
    if controller not in controllers:
        raise ValueError(f"controller must be one of {sorted(controllers)}, got {controller!r}")
    cp = controllers[controller]
    keys = jax.random.split(jax.random.key(0), seeds)
    # the loop run_monte_carlo compiles: the seeds' references drawn beforehand, in a program of their own
    references, _ = rollout.jitted_draw_references(make_reference)(keys)
    loop = rollout._jitted_drawn_monte_carlo(world, None, n_steps, rollout.node_classes((wp, cp)))
    t0 = time.perf_counter()
    traced = loop.trace(wp, cp, keys, references)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            compiled = lowered.compile()
        t3 = time.perf_counter()
        events = compile_events(d)
    hlo = compiled.as_text()
    python_frames = {k for k in events if k.startswith("$")}   # the Python frames around XLA's compile
    ranked = sorted(((k, v) for k, v in events.items() if k not in python_frames), key=lambda kv: -kv[1][0])
    return {"controller": controller, "seeds": seeds, "trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2,
            "fusions": hlo.count(" fusion("), "while_loops": hlo.count(" while("),
            "events": {k: {"s": round(s, 3), "count": n} for k, (s, n) in ranked[:top]},
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "load_avg_1m": os.getloadavg()[0]}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--controller", default="constant_phi_full")
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--top", type=int, default=12)
    a = p.parse_args(argv)
    print(json.dumps(profile(a.controller, a.seeds, a.top)), flush=True)


if __name__ == "__main__":
    main()
