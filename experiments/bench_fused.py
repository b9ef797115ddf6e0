"""The fused closed loop (`envs.tracked_fused`) on this device: its agreement with the library's loop, and its speed
per kernel setting (seeds per instance x Triton warps x column tile of Phi's layers [x pipeline stages][-ORDER of
the products, with an optional output tile]), on the bench's DNN-Phi problem (`experiments.bench_rollout`).

    python -m experiments.bench_fused [--batch 262144] [--steps 1200]
                                      [--settings 128x4x64-resident64-half-tail,128x4x64-transposed64-xla-chunks]
                                      [--parity-seeds 4096] [--repeats 2] [--best-file PATH] [--compare A,B[,C...]]

Prints one JSON line per measurement:
* ``parity``: both loops on the same ``--parity-seeds`` seeds x ``--steps`` steps; the relative difference of the
  cumulative error and the largest difference of the last theta_hat, over seeds (max and median). On a GPU both
  loops multiply in TF32 and sum in their own orders, so they agree to about 1e-3, not to float32's 1e-7 (the CPU
  test, `tests/test_tracked_fused.py`, checks 2e-5);
* ``fused``: per setting, the compile and the best of ``--repeats`` calls at ``--batch`` seeds, as steps/s and ns per
  seed-step (a setting that fails to compile is reported with its error);
* ``fused_compare`` (``--compare A,B[,C...]``): each setting after the first against it on the parity seeds,
  bit-identical or how far apart;
* ``best``: the fastest setting (also written to ``--best-file``, for a later ``bench_rollout --phi dnn_fused:S``).
It is meant for a GPU: on a CPU the kernel runs in Pallas's interpreter (use a small batch).
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from experiments.bench_rollout import Problem


def parity(problem: Problem, seeds: int, against: str = "library") -> dict:
    """The fused loop (``problem``) against the library's loop on the same seeds; with ``against="highest"``
    instead the library's loop at XLA's default matmul precision against itself at "highest" (float32 products,
    not TF32): how far the loop's own sensitivity carries a change of rounding, to read the first against."""
    keys = problem.keys(seeds)
    lib = Problem("dnn", problem.steps)
    theta_lib, err_lib = jax.block_until_ready(lib.jax_metrics()(lib.wp, lib.cp, keys))
    if against == "highest":
        with jax.default_matmul_precision("highest"):
            theta, err = jax.block_until_ready(lib.jax_metrics()(lib.wp, lib.cp, keys))
    else:
        theta, err = jax.block_until_ready(problem.jax_metrics()(problem.wp, problem.cp, keys))
    rel = np.abs(np.asarray(err) - np.asarray(err_lib)) / np.abs(np.asarray(err_lib))
    dtheta = np.abs(np.asarray(theta) - np.asarray(theta_lib)).max(axis=-1)
    return {"bench": "fused_parity" if against == "library" else "library_precision", "seeds": seeds,
            "steps": problem.steps, "setting": problem.phi if against == "library" else "default vs highest",
            "cumulative_error_rel_max": float(rel.max()), "cumulative_error_rel_median": float(np.median(rel)),
            "theta_abs_max": float(dtheta.max()), "theta_abs_median": float(np.median(dtheta)),
            "theta_scale": float(np.abs(np.asarray(theta_lib)).max()),
            "seeds_rel_above_1e-3": int((rel > 1e-3).sum()), "worst_seeds": np.argsort(-rel)[:5].tolist(),
            "finite": bool(np.isfinite(np.asarray(err)).all() and np.isfinite(np.asarray(theta)).all())}


def compare(a: str, b: str, seeds: int, steps: int) -> dict:
    """Two fused settings on the same seeds: whether their outputs are bit-identical, and how far apart they are
    (e.g. ``128x4x64-transposed64-kernel`` against ``128x4x64-transposed64-xla``: the same products, the operands
    rounded to TF32 in the kernel or by XLA's pipeline)."""
    pa, pb = Problem(f"dnn_fused:{a}", steps), Problem(f"dnn_fused:{b}", steps)
    keys = pa.keys(seeds)
    (ta, ea), (tb, eb) = [jax.tree.map(np.asarray, jax.block_until_ready(p.jax_metrics()(p.wp, p.cp, keys)))
                          for p in (pa, pb)]
    rel = np.abs(ea - eb) / np.abs(eb)
    return {"bench": "fused_compare", "settings": [a, b], "seeds": seeds, "steps": steps,
            "bit_identical": bool(np.array_equal(ta, tb) and np.array_equal(ea, eb)),
            "seeds_differing": int((np.any(ta != tb, axis=-1) | (ea != eb)).sum()),
            "cumulative_error_rel_max": float(rel.max()), "cumulative_error_rel_median": float(np.median(rel)),
            "theta_abs_max": float(np.abs(ta - tb).max())}


def time_setting(setting: str, batch: int, steps: int, repeats: int) -> dict:
    problem = Problem(f"dnn_fused:{setting}", steps)
    from envs.tracked_fused import default_padding

    block, warps, chunk, stages, order, tile, rounding, padding = problem.fused
    padding = padding or default_padding(order)
    row = {"bench": "fused", "setting": setting, "block": block, "num_warps": warps, "chunk": chunk,
           "num_stages": stages, "order": order, "tile": tile, "rounding": rounding, "padding": padding,
           "batch": batch, "steps": steps}
    keys = problem.keys(batch)
    try:
        f = problem.jax_metrics()
        t0 = time.perf_counter()
        jax.block_until_ready(f(problem.wp, problem.cp, keys))
        row["compile_s"] = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(problem.wp, problem.cp, keys))
            times.append(time.perf_counter() - t0)
    except Exception as e:   # noqa: BLE001  a setting Triton cannot compile (e.g. out of registers) is a result
        row["error"] = f"{type(e).__name__}: {str(e)[:400]}"
        return row
    t = min(times)
    row.update(seconds=t, closed_loop_steps_per_s=batch * steps / t, ns_per_seed_step=t / (batch * steps) * 1e9)
    return row


def main(argv=None) -> list:
    from magic_jax.report import device_description

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=262144)
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--settings",
                   default="128x4x64-resident64-half-tail,128x4x64-resident64-kernel-chunks,"
                           "128x4x64-transposed64-xla-chunks")
    p.add_argument("--parity-seeds", type=int, default=4096, help="0: no parity run")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--best-file", default=None)
    p.add_argument("--compare", default=None, metavar="A,B[,C...]",
                   help="settings run on the parity seeds, each after the first against it: bit-identical or how "
                        "far apart")
    p.add_argument("--precision-check", action="store_true",
                   help="also the library's loop at default against highest matmul precision, same seeds")
    args = p.parse_args(argv)
    common = {"device": device_description(), "backend": jax.default_backend(), "jax": jax.__version__}
    settings = [s for s in args.settings.split(",") if s]
    rows = []

    def emit(row):
        row = {**row, **common}
        print(json.dumps(row), flush=True)
        rows.append(row)

    for s in settings:
        emit(time_setting(s, args.batch, args.steps, args.repeats))
    timed = [r for r in rows if r["bench"] == "fused" and "seconds" in r]
    if args.parity_seeds and timed:   # with the fastest setting (each setting sums in its own order)
        best = min(timed, key=lambda r: r["seconds"])["setting"]
        try:
            emit(parity(Problem(f"dnn_fused:{best}", args.steps), args.parity_seeds))
        except Exception as e:  # noqa: BLE001  reported, and the best setting is still written
            emit({"bench": "fused_parity", "setting": best, "error": f"{type(e).__name__}: {str(e)[:400]}"})
    if args.compare and args.parity_seeds:
        a, *others = args.compare.split(",")
        for b in others:
            try:
                emit(compare(a, b, args.parity_seeds, args.steps))
            except Exception as e:  # noqa: BLE001
                emit({"bench": "fused_compare", "settings": [a, b], "error": f"{type(e).__name__}: {str(e)[:400]}"})
    if args.precision_check and args.parity_seeds:
        emit(parity(Problem("dnn", args.steps), args.parity_seeds, against="highest"))
    timed = [r for r in rows if r["bench"] == "fused" and "seconds" in r]
    if timed:
        best = min(timed, key=lambda r: r["seconds"])
        emit({"bench": "fused_best", "setting": best["setting"], "closed_loop_steps_per_s":
              best["closed_loop_steps_per_s"]})
        if args.best_file:
            with open(args.best_file, "w") as fh:
                fh.write(best["setting"])
    return rows


if __name__ == "__main__":
    main()
