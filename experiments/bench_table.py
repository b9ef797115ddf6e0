"""The closed-loop table of BENCHMARKS.md from a `make bench` summary.json (never typed by hand).

    python -m experiments.bench_table results/bench/summary.json

Prints the run's command, device, versions and speed settings, then one markdown row per Phi and batch size: JAX and
NumPy closed-loop steps/s, their ratio, JAX's compile time, XLA's FLOPs per step, the roofline and the fraction of it
reached, and the load average. Rows come from the ``bench_rollout`` records of the summary.
"""
from __future__ import annotations

import argparse
import json
import sys

HEADER = ("| Phi | seeds | JAX steps/s | NumPy steps/s | JAX / NumPy | JAX compile s | FLOPs / step (XLA) | "
          "roofline steps/s | JAX % of roofline | load avg |\n"
          "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
PHI_NAMES = {"constant": "constant Phi", "dnn": "DNN Phi"}


def closed_loop_rows(summary: dict) -> list[str]:
    """Markdown rows of the summary's bench_rollout closed-loop records, in the order they were measured."""
    try:
        records = summary["benchmarks"]["bench_rollout"]["records"]
    except (KeyError, TypeError):
        raise ValueError("the summary holds no bench_rollout records (run `python -m experiments bench --only "
                         "bench_rollout`)") from None
    jax_rows = [r for r in records if r.get("bench") == "closed_loop" and r.get("impl") == "jax"]
    numpy = {(r["phi"], r["batch"]): r for r in records if r.get("bench") == "closed_loop" and r.get("impl") == "numpy"}
    rows = []
    for r in jax_rows:
        n = numpy.get((r["phi"], r["batch"]))
        np_rate = f"{n['closed_loop_steps_per_s']:,.0f}" if n else "-"
        ratio = f"{r['jax_over_numpy']:.2f}x" if "jax_over_numpy" in r else "-"
        rows.append(f"| {PHI_NAMES.get(r['phi'], r['phi'])} | {r['batch']} | {r['closed_loop_steps_per_s']:,.0f} | "
                    f"{np_rate} | {ratio} | {r['compile_s']:.0f} | {r['roofline_flops_per_step']:,.0f} | "
                    f"{r['roofline_steps_per_s']:,.0f} | {100 * r['roofline_fraction']:.1f} % | "
                    f"{r['load_avg_1m']:.1f} |")
    return rows


def table(summary: dict) -> str:
    peaks = [r for r in summary["benchmarks"]["bench_rollout"]["records"] if r.get("bench") == "peaks"]
    lines = [f"`{summary.get('command')}`, started {summary.get('started_utc')}, {summary.get('device')}, "
             f"versions {summary.get('versions')}, speed settings {summary.get('env')}"]
    if peaks:
        lines.append(f"peaks measured in the same run: matmul {peaks[0]['matmul_gflops']:.0f} GFLOP/s, in-place copy "
                     f"{peaks[0]['copy_gbs']:.0f} GB/s")
    lines += ["", HEADER, *closed_loop_rows(summary)]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("summary", help="a make bench summary.json (results/bench/summary.json)")
    a = p.parse_args(argv)
    with open(a.summary) as f:
        print(table(json.load(f)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
