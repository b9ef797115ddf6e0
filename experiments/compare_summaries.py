"""Compare two results trees value by value: what a refactor must leave unchanged.

    python -m experiments.compare_summaries OLD NEW [--rtol 0] [--ignore KEY ...] [--show 10]

Every ``summary*.json`` under OLD is paired with the file at the same relative path under NEW. Timing and device
fields (`magic_jax.report.TIMING_KEYS`: wall times, compile clocks, throughput) are dropped at every depth; every
other number must agree to ``--rtol`` (default 0: bit for bit, NaN equal to NaN) and every other value exactly.
``--ignore`` drops more keys at any depth (e.g. ``out`` and ``checkpoint``, paths that name each clone).
Prints one line of counts, then the ``--show`` largest relative differences; exits 1 if any value differs or a
file is missing from NEW.
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys

from magic_jax.report import TIMING_KEYS, without_timing


def flatten(obj, prefix: str = ""):
    """(path, leaf) for every leaf of a JSON-like object; paths as ``a/b[2]/c``."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from flatten(v, f"{prefix}/{k}" if prefix else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from flatten(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def relative_difference(a, b) -> float:
    """|a - b| / max(|a|, |b|); 0 for equal numbers (NaN equal to NaN, equal infinities), inf for a NaN against a
    number or unequal infinities."""
    a, b = float(a), float(b)
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def compare_trees(old: str, new: str, rtol: float = 0.0, ignore=()) -> dict:
    """{files, values, differing: [(relative difference, file, path, old, new)], missing: [files]} for the
    summaries under ``old`` against those under ``new`` (see the module docstring)."""
    for d in (old, new):
        if not os.path.isdir(d):
            raise ValueError(f"{d!r} is not a directory")
    keys = TIMING_KEYS | frozenset(ignore)
    files = sorted(glob.glob(os.path.join(old, "**", "summary*.json"), recursive=True))
    if not files:
        raise ValueError(f"no summary*.json under {old!r}")
    values, differing, missing = 0, [], []
    for f in files:
        rel = os.path.relpath(f, old)
        g = os.path.join(new, rel)
        if not os.path.exists(g):
            missing.append(rel)
            continue
        with open(f) as fa, open(g) as fb:
            a = dict(flatten(without_timing(json.load(fa), keys)))
            b = dict(flatten(without_timing(json.load(fb), keys)))
        for path in sorted(set(a) | set(b)):
            values += 1
            x, y = a.get(path, "<absent>"), b.get(path, "<absent>")
            if _number(x) and _number(y):
                r = relative_difference(x, y)
                if r > rtol:
                    differing.append((r, rel, path, x, y))
            elif x != y:
                differing.append((math.inf, rel, path, x, y))
    differing.sort(key=lambda d: -d[0])
    return {"files": len(files) - len(missing), "values": values, "differing": differing, "missing": missing}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--rtol", type=float, default=0.0)
    p.add_argument("--ignore", nargs="*", default=[])
    p.add_argument("--show", type=int, default=10)
    a = p.parse_args(argv)
    try:
        out = compare_trees(a.old, a.new, a.rtol, a.ignore)
    except ValueError as e:
        p.error(str(e))
    n_diff = len(out["differing"])
    print(f"{out['files']} files, {out['values']} values: {out['values'] - n_diff} equal, {n_diff} differ"
          f"{f' (rtol {a.rtol:g})' if a.rtol else ''}; {len(out['missing'])} missing from {a.new}")
    for r, rel, path, x, y in out["differing"][:a.show]:
        print(f"  {r:.3g}  {rel}: {path}  {x!r} -> {y!r}")
    for rel in out["missing"]:
        print(f"  missing: {rel}")
    return 1 if n_diff or out["missing"] else 0


if __name__ == "__main__":
    sys.exit(main())
