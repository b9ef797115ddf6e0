"""Time the pieces of one closed-loop step (world, Phi, law, adaptation) and the whole step, each as a lax.scan
over time vmapped over seeds, on the bench's DNN-Phi problem (`experiments.bench_rollout.Problem`).

    python -m experiments.profile_rollout [--batch 1024] [--steps 200] [--as-written]
    python -m experiments.profile_rollout --fusions [--batch 1024] [--steps 200] [--top 12]

Prints one JSON line per piece: seconds per closed-loop step per seed (best of 3 after compiling).

``--kernels`` (for a GPU) runs the same call under the profiler and sums the device's kernel events (what ran on
the GPU, not the host's launches) by kernel and by the HLO op that launched it; ``--hlo FILE`` also writes the
optimised module's text there. One JSON line: device microseconds per seed-step in all, per kind, and the top ops.

``--fusions`` instead runs the bench's whole closed loop (`Problem.jax_metrics`, as `make bench` times it) once under
``jax.profiler.trace`` and attributes its CPU time to the optimised program's thunks, grouped by what XLA made of
them: its own fusions and dots, library fusions (YNNPACK, ``__ynn_fusion``) of a matrix product or of a reduction
(read from the fusion's ``op_name``), or custom calls (LAPACK). One JSON line: microseconds per seed-step per group,
and the top thunks. It shows what ``MAGIC_JAX_YNN_FUSIONS`` and ``MAGIC_JAX_SMALL_OPS`` change.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import time

import jax
import jax.numpy as jnp

from experiments.bench_rollout import Problem
from magic_jax.adaptation import adaptation_step
from magic_jax.basis import control_matrix_correction, regressor
from magic_jax.control import control, init_controller


def timed(f, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best, compile_s


def pieces(problem: Problem, batch: int, steps: int, small_ops: bool = True) -> dict:
    """{piece: microseconds per seed-step}: world (observe + step), phi (the basis), law (B_hat, u, H), adaptation
    (one ``adaptation_step``), full_step (all of it, as in `magic_jax.rollout.rollout`); each a scan of ``steps``
    over ``batch`` seeds. ``small_ops``: the controller pieces as `magic_jax.small_ops` rewrites them (as the
    rollout runs them), else as written."""
    from magic_jax.interfaces import Obs
    from magic_jax.small_ops import small_ops_elementwise

    fast = small_ops_elementwise if small_ops else (lambda f: f)
    world, wp, cp = problem.world, problem.wp, problem.cp
    keys = problem.keys(batch)
    ws0 = jax.vmap(lambda k: world.reset(wp, k))(keys)
    cs0 = jax.vmap(lambda k: init_controller(cp))(keys)
    ref = jax.vmap(problem.make_reference)(keys)
    obs0 = jax.vmap(lambda ws: world.observe(wp, ws))(ws0)
    phi0 = jax.vmap(cp.basis)(obs0.x, obs0.features)
    H0, y0 = 0.1 * jax.random.normal(jax.random.key(3), (batch, 2, 4)), jnp.full((batch, 2), 0.01)
    Sample = type("Sample", (), {})

    def sample(k):
        r = Sample()
        r.v, r.v_dot = ref.v[:, k], ref.v_dot[:, k]
        return r

    def world_body(ws, k):
        obs = jax.vmap(lambda s: world.observe(wp, s))(ws)
        return jax.vmap(lambda s, u: world.step(wp, s, u))(ws, 0.3 + 0.0 * obs.v)

    def phi_body(x, k):
        return x + 1e-6 * jax.vmap(cp.basis)(x, obs0.features).sum((-1, -2))

    @fast
    def law(x, phi, v, v_dot):
        o = Obs(pose=jnp.zeros(3), v=x, x=x, features=jnp.zeros(1), terrain=jnp.zeros((), jnp.int32))
        r = Sample()
        r.v, r.v_dot = v, v_dot
        u, _, _ = cp.law.control(o, r, cp.law.B + control_matrix_correction(phi, cp.theta0))
        return x + 1e-6 * regressor(phi, u).sum(-1)

    def law_body(x, k):
        return jax.vmap(law)(x, phi0, ref.v[:, k], ref.v_dot[:, k])

    @fast
    def adapt(st, H, y):
        return adaptation_step(st, H, y, H, y, cp.dt, cp.adaptation, cp.config, cp.theta_prior)

    def adapt_body(st, k):
        return jax.vmap(adapt)(st, H0, y0)

    fast_control = fast(control)

    def full_body(carry, k):
        def one(ws, cs, v, v_dot):
            obs = world.observe(wp, ws)
            r = Sample()
            r.v, r.v_dot = v, v_dot
            u, cs, _ = fast_control(cp, cs, obs, r)
            return world.step(wp, ws, u), cs

        return jax.vmap(one)(*carry, ref.v[:, k], ref.v_dot[:, k])

    out = {}
    for name, body, c in (("world", world_body, ws0), ("phi", phi_body, obs0.x), ("law", law_body, obs0.x),
                          ("adaptation", adapt_body, cs0.adaptation), ("full_step", full_body, (ws0, cs0))):
        f = jax.jit(lambda c, body=body: jax.lax.scan(lambda c, k: (body(c, k), None), c, jnp.arange(steps))[0])
        best, comp = timed(f, c)
        out[name] = {"us_per_seed_step": 1e6 * best / (batch * steps), "compile_s": comp}
    return out


CONTROL_FLOW = ("while", "conditional", "call")   # their trace events hold their bodies' events: not counted


def thunk_kinds(hlo_text: str) -> dict:
    """{instruction name: kind} of the thunks of an optimised HLO module's text: "library dot" / "library reduce" /
    "library other" for YNNPACK fusions (by their ``op_name``), "xla fusion", "xla dot", "custom call <target>"
    (LAPACK, ...), or "xla <opcode>"; control flow is left out (its events nest its bodies')."""
    kinds = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.-]+) = .*? ([a-z-]+)\(", line)
        if not m or m.group(2) in CONTROL_FLOW:
            continue
        name, opcode = m.groups()
        if opcode == "fusion" and ('"__ynn_fusion"' in line or "__xnn_fusion" in line):
            op = re.search(r'op_name="([^"]*)"', line)
            op = op.group(1).rsplit("/", 1)[-1] if op else ""
            kinds[name] = ("library dot" if op.startswith("dot") else
                           "library reduce" if op.startswith("reduce") else "library other")
        elif opcode == "custom-call":
            target = re.search(r'custom_call_target="([^"]*)"', line)
            kinds[name] = f"custom call {target.group(1) if target else '?'}"
        else:
            kinds[name] = f"xla {opcode}"
    return kinds


def traced_bench_call(problem: Problem, batch: int, read_events, hlo_path: str | None = None):
    """(thunk kinds of the optimised module, wall seconds, ``read_events(trace_dir)``) of one bench call
    (`Problem.jax_metrics`, compiled and run once before) under ``jax.profiler.trace``; ``hlo_path``: write the
    optimised module's text there."""
    import tempfile

    f, keys = problem.jax_metrics(), problem.keys(batch)
    args = (problem.wp, problem.cp, keys)
    compiled = f.lower(*args).compile()
    text = compiled.as_text()
    if hlo_path:
        with open(hlo_path, "w") as fh:
            fh.write(text)
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            wall = time.perf_counter() - t0
        return thunk_kinds(text), wall, read_events(d)


def fusion_profile(problem: Problem, batch: int, top: int = 12) -> dict:
    """CPU time of one bench call per kind of thunk (`thunk_kinds`) and the top thunks, in microseconds per
    seed-step (summed over threads and devices, so it can exceed the wall time)."""
    from experiments.profile_compile import compile_events

    kinds, wall, events = traced_bench_call(problem, batch, compile_events)
    per = 1e6 / (batch * problem.steps)
    groups = collections.Counter()
    timed = {name: sec for name, (sec, _) in events.items() if name in kinds}
    for name, sec in timed.items():
        groups[kinds[name]] += sec * per
    ranked = sorted(timed.items(), key=lambda kv: -kv[1])[:top]
    return {"batch": batch, "steps": problem.steps, "wall_us_per_seed_step": wall * per,
            "fusions": sum(k in ("xla fusion", "library dot", "library reduce", "library other") for k in kinds.values()),
            "us_per_seed_step": dict(sorted(groups.items(), key=lambda kv: -kv[1])),
            "top": [{"fusion": n, "kind": kinds[n], "us_per_seed_step": sec * per} for n, sec in ranked]}


def device_events(trace_dir: str) -> list:
    """The complete ("X") events of the Perfetto trace under trace_dir that ran on a device (a process named
    ``/device:...``, not ``/host:...``), each as (name, hlo_op or None, seconds)."""
    from experiments.profile_compile import perfetto_events

    events = perfetto_events(trace_dir)
    device_pids = {e["pid"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
                   and str(e.get("args", {}).get("name", "")).startswith("/device:")}
    return [(e["name"], (e.get("args") or {}).get("hlo_op"), e["dur"] / 1e6) for e in events
            if e.get("ph") == "X" and e.get("pid") in device_pids]


def kernel_profile(problem: Problem, batch: int, top: int = 20, hlo_path: str | None = None) -> dict:
    """Device time of one bench call (`Problem.jax_metrics`), summed by the HLO op that launched each kernel (its
    kind from ``thunk_kinds``), in microseconds per seed-step; ``hlo_path``: write the optimised module there.
    On a backend without device events (the CPU) the sums are empty and ``device_events`` is 0."""
    kinds, wall, events = traced_bench_call(problem, batch, device_events, hlo_path)
    per = 1e6 / (batch * problem.steps)
    by_op, by_kind, launches = collections.Counter(), collections.Counter(), collections.Counter()
    for name, op, sec in events:
        key = op or name
        by_op[key] += sec * per
        launches[key] += 1
        by_kind[kinds.get(op, "unattributed") if op else "unattributed"] += sec * per
    ranked = sorted(by_op.items(), key=lambda kv: -kv[1])[:top]
    return {"batch": batch, "steps": problem.steps, "wall_us_per_seed_step": wall * per,
            "device_events": len(events), "device_us_per_seed_step": sum(by_op.values()),
            "launches_per_step": len(events) / problem.steps,
            "us_per_seed_step": dict(sorted(by_kind.items(), key=lambda kv: -kv[1])),
            "top": [{"op": n, "kind": kinds.get(n, "?"), "launches": launches[n], "us_per_seed_step": t}
                    for n, t in ranked]}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--phi", default="dnn")
    p.add_argument("--as-written", action="store_true", help="without magic_jax.small_ops (the loop before it)")
    p.add_argument("--fusions", action="store_true", help="time the whole bench loop by fusion (module docstring)")
    p.add_argument("--kernels", action="store_true", help="sum the device's kernels by HLO op (module docstring)")
    p.add_argument("--hlo", default=None, help="with --kernels: write the optimised module's text to this file")
    p.add_argument("--top", type=int, default=12)
    a = p.parse_args(argv)
    if a.kernels:
        from magic_jax.report import speed_settings

        print(json.dumps({**kernel_profile(Problem(a.phi, a.steps), a.batch, a.top, a.hlo), "phi": a.phi,
                          "env": speed_settings(), "backend": jax.default_backend(),
                          "load_avg_1m": os.getloadavg()[0]}), flush=True)
        return
    if a.fusions:
        from magic_jax.report import speed_settings

        print(json.dumps({**fusion_profile(Problem(a.phi, a.steps), a.batch, a.top), "phi": a.phi,
                          "env": speed_settings(), "load_avg_1m": os.getloadavg()[0]}), flush=True)
        return
    res = pieces(Problem(a.phi, a.steps), a.batch, a.steps, small_ops=not a.as_written)
    for k, v in res.items():
        print(json.dumps({"piece": k, "phi": a.phi, "batch": a.batch, "small_ops": not a.as_written, **v,
                          "load_avg_1m": os.getloadavg()[0]}), flush=True)


if __name__ == "__main__":
    main()
