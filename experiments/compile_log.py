"""Where a run's compile time goes, from its ``JAX_LOG_COMPILES=1`` log: trace, lowering and XLA compile seconds per
program and per experiment.

    JAX_LOG_COMPILES=1 python -m experiments eval --seeds 40 > eval.log 2>&1
    python -m experiments.compile_log eval.log [--top 15]

Experiments are split at the CLI's ``== name (N seeds)`` and ``== name: ...`` lines. Each program is named as JAX logs it (``jit(loop)``; a
traced function by its Python name). Prints one table per experiment: seconds of tracing, lowering (jaxpr to MLIR)
and XLA compiling, and how many XLA compiles, for the ``--top`` programs by total time and for all of them.
"""
from __future__ import annotations

import argparse
import collections
import re

_STAGE = re.compile(r"Finished (tracing \+ transforming|tracing|jaxpr to MLIR module conversion|XLA compilation) "
                    r"(?:of |for )?(\S+?)(?: for (?:jit|pjit))? in ([0-9.eE+-]+) sec")
_EXPERIMENT = re.compile(r"^== (\w+) \(\d+ seeds?\)")   # the CLI's header of each experiment
# ... and its last line: name, wall seconds, compiling seconds (experiments.cli prints it)
FINISHED = re.compile(r"^== (\w+): ([0-9.]+) s, of which compiling ([0-9.]+) s")
_STAGES = ("trace", "lower", "xla")
_KIND = {"tracing + transforming": "trace", "tracing": "trace", "jaxpr to MLIR module conversion": "lower",
         "XLA compilation": "xla"}


def _record() -> dict:
    return {**{k: 0.0 for k in _STAGES}, "compiles": 0}


def parse(lines) -> dict:
    """{experiment: {program: {"trace": s, "lower": s, "xla": s, "compiles": n}}} of a JAX_LOG_COMPILES log."""
    out = collections.OrderedDict()
    unnamed = "(outside any experiment)"
    current = unnamed
    for line in lines:
        m = _EXPERIMENT.match(line)
        if m:
            current = m.group(1)
            continue
        m = FINISHED.match(line)
        if m:
            if current == unnamed and unnamed in out:          # one experiment run alone prints no header
                out[m.group(1)] = out.pop(unnamed)
            current = unnamed
            continue
        m = _STAGE.search(line)
        if not m:
            continue
        kind, name, seconds = _KIND[m.group(1)], m.group(2), float(m.group(3))
        name = name if name.startswith(("jit(", "pmap(")) else f"jit({name})"
        prog = out.setdefault(current, {}).setdefault(name, _record())
        prog[kind] += seconds
        prog["compiles"] += kind == "xla"
    return out


def table(programs: dict, top: int) -> list[str]:
    rows = sorted(programs.items(), key=lambda kv: -sum(kv[1][k] for k in _STAGES))
    total = {k: sum(p[k] for p in programs.values()) for k in (*_STAGES, "compiles")}
    lines = ["| program | compiles | trace s | lower s | XLA s | total s |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, p in rows[:top] + [("**all**", total)]:
        lines.append(f"| {name} | {p['compiles']} | {p['trace']:.2f} | {p['lower']:.2f} | {p['xla']:.2f} | "
                     f"{sum(p[k] for k in _STAGES):.2f} |")
    return lines


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("--top", type=int, default=15)
    args = p.parse_args(argv)
    with open(args.log, errors="replace") as f:
        parsed = parse(f)
    for experiment, programs in parsed.items():
        print(f"\n## {experiment}\n")
        print("\n".join(table(programs, args.top)))
    every = collections.defaultdict(_record)
    for programs in parsed.values():
        for name, prog in programs.items():
            for k, v in prog.items():
                every[name][k] += v
    print("\n## all experiments\n")
    print("\n".join(table(dict(every), args.top)))
    return parsed


if __name__ == "__main__":
    main()
