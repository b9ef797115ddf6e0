"""One command line for every experiment and benchmark: ``python -m experiments NAME [options]``.

    python -m experiments list                                   # what NAME can be
    python -m experiments sim_study --seeds 40 --set gains.R=1.0 --set duration_s=30
    python -m experiments mjx_slopes --seed-list 3,5 --out results/try
    python -m experiments train --set train.steps=500 --set data=data/my_log.npz
    python -m experiments eval            # sim_study + tracked_baseline + ackermann (``make eval``)
    python -m experiments eval_mjx        # sysid_mjx + mjx_slopes + mjx_degradation (``make eval-mjx``)
    python -m experiments bench [--only bench_rollout,bench_mjx]   # ``make bench``
    python -m experiments bench_rollout -- --batches 1,40          # a tool's own options after ``--``

Each experiment's ``default_config()`` is a typed, frozen config (`experiments.config`). ``--set a.b=value``
replaces one of its entries (the value is JSON, else a string); the key must exist and the value must have
the entry's type (numbers may be int or float where the entry is a float, ``null`` only where the entry may
be absent), so a typo fails before any work; every entry's range is checked too (`experiments.config.
check_config`), and the results and checkpoint folders must be writable. ``--show-config`` prints the
resulting config as JSON and stops.

A bad input (config, seeds, checkpoint, driving log, image), an unwritable or full disk or a diverged training
ends the program with one line on stderr naming what is wrong and exit code 1 (usage errors: 2), no traceback;
``MAGIC_JAX_TRACEBACK=1`` shows the traceback instead.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib
import json
import os
import sys
import time
from typing import Callable


def parse_seeds(seeds: int, seed_list: str | None = None) -> list[int]:
    """The seed list of ``--seeds`` / ``--seed-list`` (comma-separated integers or inclusive ranges: ``3,5,40-79``);
    ``ValueError`` for none, negatives, repeats, empty ranges or non-integers."""
    if seed_list is not None:
        parts = [s.strip() for s in seed_list.split(",") if s.strip()]
        out = []
        try:
            for part in parts:
                lo, sep, hi = part.partition("-")
                if sep and lo.strip():
                    lo, hi = int(lo), int(hi)
                    if hi < lo:
                        raise ValueError(f"--seed-list range {part!r} is empty (its end is below its start)")
                    out += list(range(lo, hi + 1))
                else:
                    out.append(int(part))
        except ValueError as e:
            if "empty" in str(e):
                raise
            raise ValueError(f"--seed-list must be comma-separated integers or ranges a-b, got {seed_list!r}") from None
        if not out:
            raise ValueError(f"--seed-list holds no seeds: {seed_list!r}")
        if min(out) < 0 or max(out) >= 2 ** 32:
            bad = min(out) if min(out) < 0 else max(out)
            raise ValueError(f"seeds must be in [0, 2**32) (jax.random.key wraps larger ones), got {bad}")
        if len(set(out)) != len(out):
            raise ValueError(f"--seed-list repeats seeds: {seed_list!r}")
        return out
    if seeds < 1 or seeds > 2 ** 32:
        raise ValueError(f"--seeds must be in [1, 2**32], got {seeds}")
    return list(range(seeds))


def _same_kind(old, new) -> bool:
    if old is None or new is None:
        return True
    if isinstance(old, bool) or isinstance(new, bool):
        return isinstance(old, bool) and isinstance(new, bool)
    if isinstance(old, (int, float)):
        return isinstance(new, (int, float)) and (isinstance(old, float) or float(new).is_integer())
    if isinstance(old, (list, tuple)):
        return isinstance(new, (list, tuple))
    return isinstance(new, type(old))


def apply_overrides(config: dict, items) -> dict:
    """A copy of ``config`` with each ``a.b=value`` of ``items`` applied (see the module docstring)."""
    out = copy.deepcopy(config)
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key=value (e.g. gains.R=1.0), got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node, parts = out, key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:i]) or "the config"
                choices = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"--set {key}: {where} has no entry {part!r}; entries: {choices}")
            if i < len(parts) - 1:
                node = node[part]
        old = node[parts[-1]]
        if not _same_kind(old, value):
            raise ValueError(f"--set {key}: expected a {type(old).__name__} like {json.dumps(old)}, got {raw!r}")
        node[parts[-1]] = value
    return out


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A registered experiment: its module, and whether ``run`` takes seeds (``run(seeds, config, out_dir)``) or
    only a config (``run(config)``, e.g. training)."""

    module: str
    doc: str
    seeded: bool = True
    out: str | None = None            # default results folder

    def load(self):
        return importlib.import_module(f"experiments.{self.module}")


EXPERIMENTS = {
    "sim_study": Experiment("sim_study", "the simulation study (sec:simulation)", out="results/sim_study"),
    "tracked_baseline": Experiment("tracked_baseline", "PD vs constant Phi on the analytic tracked model",
                                   out="results/tracked_baseline"),
    "sysid_mjx": Experiment("sysid_mjx", "system identification of the MJX tracked vehicle", seeded=False,
                            out="results/sysid"),
    "mjx_slopes": Experiment("mjx_slopes", "the slopes experiment in MJX (sec:experiments_mars_slopes_JPL)",
                             out="results/mjx_slopes"),
    "mjx_degradation": Experiment("mjx_degradation", "track degradation in MJX (tab:tracking_error_fault)",
                                  out="results/mjx_degradation"),
    "ackermann": Experiment("ackermann", "the Ackermann car on the analytic bicycle (sec:experiments_traxxas)",
                            out="results/ackermann"),
    "mjx_ackermann": Experiment("mjx_ackermann", "the Ackermann car in MJX: sysid, then the circle over concrete and grass",
                                out="results/mjx_ackermann"),
    "train": Experiment("train", "meta-train Phi (Algorithm 1)", seeded=False),
    "sweep": Experiment("sweep", "a grid or random set of config values x seeds for every controller (make sweep)"),
    # its results folder is per target (experiments.sensitivity.default_out)
    "sensitivity": Experiment("sensitivity", "an experiment's reduction (sim study, MJX slopes, analytic car, MJX "
                              "track degradation) against R/Q and the control period (two sweeps)"),
}
GROUPS = {"eval": ("sim_study", "tracked_baseline", "ackermann"), "eval_mjx": ("sysid_mjx", "mjx_slopes", "mjx_degradation",
                                                                                    "mjx_ackermann")}
BENCHMARKS = ("bench_rollout", "bench_training", "bench_encoder", "bench_mjx")
# bench_scaling (one device against all) is left out of make bench: on one device it is a 79-million-step sweep
TOOLS = BENCHMARKS + ("bench_scaling", "vfm_analysis", "make_terrains", "convert_dino")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``python -m experiments: error: ...``), exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see python -m experiments --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m experiments", description=__doc__.splitlines()[0],
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="NAME: " + ", ".join([*EXPERIMENTS, *GROUPS, "bench", *TOOLS, "list"]))
    p.add_argument("name", metavar="NAME")
    p.add_argument("--seeds", type=int, default=40, help="number of seeds: 0..N-1 (default 40)")
    p.add_argument("--seed-list", type=str, default=None,
                   help="comma-separated explicit seeds, e.g. 3,7,11 (overrides --seeds)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. --set gains.R=1.0 (repeatable)")
    p.add_argument("--out", default=None, help="results folder (experiments) or results root (groups)")
    p.add_argument("--only", default=None, help="bench: comma-separated subset of " + ", ".join(BENCHMARKS))
    p.add_argument("--show-config", action="store_true", help="print the config after --set and stop")
    return p


def configure(default, items):
    """The typed config ``default`` (an `experiments.config.Config`) with the ``--set`` ``items`` applied and
    every entry's type checked (``ValueError`` naming the entry)."""
    return type(default).from_dict(apply_overrides(default.to_dict(), items))


def group_overrides(name: str, items, strict: bool = True) -> list:
    """The ``items`` that apply to experiment ``name``, checked against its config (and its ``validate_config``
    when it has one); ``strict``: every item must apply."""
    from experiments.config import check_config

    module = EXPERIMENTS[name].load()
    config, kept = module.default_config(), []
    for item in items:
        try:
            config = configure(config, [item])
            kept.append(item)
        except ValueError:
            if strict:
                raise
    check_config(config)
    if hasattr(module, "validate_config"):
        module.validate_config(config)
    return kept


def run_experiment(name: str, seeds, overrides=(), out_dir: str | None = None, show_config: bool = False,
                   say: Callable = print):
    """Run one registered experiment with its default config and ``overrides``; returns what its run returns."""
    exp = EXPERIMENTS[name]
    module = exp.load()
    config = configure(module.default_config(), overrides)
    if show_config:
        say(json.dumps(config.to_dict(), indent=2, default=str))
        return config
    from magic_jax.report import check_writable

    if exp.seeded:
        out_dir = out_dir or exp.out
        if out_dir is not None:
            check_writable(out_dir, "--out")
        return module.run(seeds, config, out_dir=out_dir)
    if out_dir is not None:
        config = config.replace(**({"results": out_dir} if "results" in config else {"out": out_dir}))
    for key in ("results", "out"):
        if key in config and isinstance(config[key], str):
            check_writable(config[key], f"config entry {key}")
    return module.run(config)


def tool_args(argv, doc: str, out_default, flag: str, flag_help: str):
    """Parsed ``[--out DIR] [--FLAG]`` of a file-writing tool (`experiments.make_terrains`,
    `experiments.vfm_analysis`), with ``args.out`` created."""
    from pathlib import Path

    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=out_default)
    parser.add_argument(f"--{flag}", action="store_true", help=flag_help)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


# What ``make bench`` passes to each benchmark (summary.json records it): the whole default training run of
# bench_training (5-16 min on the 2-core CPU) is left out so that make bench stays under 10 min there; run
# ``python -m experiments bench_training`` for it.
BENCH_ARGS = {"bench_training": ["--skip-train"]}
# On several JAX CPU devices (MAGIC_JAX_CPU_DEVICES, which make bench sets) bench_training's data-parallel step at
# K = 4 096 hangs: every thread waits on a futex at 0 % CPU (found 2026-12-18; with one device it finishes, 3.2e4
# windows/s). Until that is found, make bench measures K = 70 alone there.
MULTI_CPU_DEVICE_ARGS = {"bench_training": ["--ks", "70"]}


def bench_args(name: str, platform: str, device_count: int) -> list:
    """What ``make bench`` passes to benchmark ``name`` on ``device_count`` devices of ``platform``."""
    extra = MULTI_CPU_DEVICE_ARGS.get(name, []) if platform == "cpu" and device_count > 1 else []
    return [*BENCH_ARGS.get(name, []), *extra]


class _JsonLines:
    """A stdout that passes everything through and keeps every line that parses as a JSON object."""

    def __init__(self, out):
        self.out, self.records, self._buf = out, [], ""

    def write(self, text):
        self.out.write(text)
        self._buf += text
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            if line.startswith("{"):
                try:
                    self.records.append(json.loads(line))
                except ValueError:
                    pass
        return len(text)

    def flush(self):
        self.out.flush()


def run_benchmarks(only: str | None = None, out_dir: str = "results/bench") -> list:
    """``make bench``: every benchmark module (or ``only`` a comma-separated subset); returns the failed ones.

    Writes ``out_dir/summary.json``: device, versions, the load average before and after each benchmark, its exact
    command, wall time and every JSON line it printed."""
    import contextlib
    import os

    from magic_jax.report import atomic_write_text, device_description, speed_settings, versions

    import jax   # after magic_jax, whose settings are read at its import

    failed = []
    names = [m for m in (only or ",".join(BENCHMARKS)).split(",") if m]
    for name in names:
        if name not in BENCHMARKS:
            raise ValueError(f"unknown benchmark {name!r}; expected one of {BENCHMARKS}")
    summary = {"command": "python -m experiments bench" + (f" --only {only}" if only else ""),
               "device": device_description(), "cpu_count": os.cpu_count(), "versions": versions(),
               "env": speed_settings(),
               "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "benchmarks": {}}
    for name in names:
        try:
            module = importlib.import_module(f"experiments.{name}")
        except ModuleNotFoundError as e:
            print(f"# {name}: not available ({e})", flush=True)
            summary["benchmarks"][name] = {"error": f"not available ({e})"}
            continue
        print(f"# {name}", flush=True)
        args = bench_args(name, jax.default_backend(), jax.device_count())
        entry = {"command": " ".join(["python -m experiments", name, *(["--", *args] if args else [])]),
                 "load_avg_before": list(os.getloadavg())}
        t0, sink = time.perf_counter(), _JsonLines(sys.stdout)
        try:
            with contextlib.redirect_stdout(sink):
                module.main(list(args))
        except Exception as e:  # keep going: one broken benchmark should not hide the others
            print(f"# {name} failed: {type(e).__name__}: {e}", flush=True)
            failed.append(name)
            entry["error"] = f"{type(e).__name__}: {e}"
        entry.update(seconds=time.perf_counter() - t0, load_avg_after=list(os.getloadavg()), records=sink.records)
        summary["benchmarks"][name] = entry
        atomic_write_text(os.path.join(out_dir, "summary.json"), json.dumps(summary, indent=2) + "\n")
    return failed


def error_line(e: BaseException) -> str:
    """One line for an error the CLI reports instead of a traceback (an OSError as ``file: reason``)."""
    if isinstance(e, OSError) and e.strerror:
        text = f"{e.filename}: {e.strerror}" if e.filename is not None else e.strerror
    else:
        text = str(e) or type(e).__name__
    return " ".join(text.split())


COMPILATION_CACHE = ".cache/jax"   # per clone; MAGIC_JAX_COMPILATION_CACHE=<dir> moves it, =0 turns it off


def enable_compilation_cache() -> str | None:
    """JAX's persistent compilation cache for every command of this CLI: a rerun (make eval after make train, a
    sweep after the experiment, a second seed set) loads the compiled closed loops instead of compiling them again.
    JAX keys each entry by the computation, the JAX/XLA versions and the flags, so a changed program compiles
    anew; results are unchanged. A cache dir set by JAX_COMPILATION_CACHE_DIR is kept. Returns the dir (None: off)."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = os.environ.get("MAGIC_JAX_COMPILATION_CACHE", COMPILATION_CACHE)
    if path.strip().lower() in ("", "0", "off", "false"):
        return None
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)   # most of make eval's compiles are short
    return path


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough = []
    if "--" in argv:
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    p = _parser()
    args = p.parse_args(argv)
    name = args.name
    if name == "list":
        for n, e in EXPERIMENTS.items():
            print(f"{n:18s} {e.doc}")
        for n, members in GROUPS.items():
            print(f"{n:18s} runs {', '.join(members)}")
        print(f"{'bench':18s} runs {', '.join(BENCHMARKS)}")
        print(f"{'tools':18s} {', '.join(TOOLS)} (their own options after --)")
        return 0
    if name != "bench" and name not in BENCHMARKS:
        enable_compilation_cache()        # benchmarks time compilation, so they never read a cache
    if name in TOOLS:
        rc = importlib.import_module(f"experiments.{name}").main(passthrough)
        return rc if isinstance(rc, int) else 0   # benchmarks return their records
    if passthrough:
        p.error(f"{name} takes no options after --")
    if name == "bench":
        try:
            failed = run_benchmarks(args.only, args.out or "results/bench")
        except ValueError as e:
            p.error(str(e))
        if failed:
            sys.exit(f"benchmarks failed: {failed}")
        return 0
    if name not in EXPERIMENTS and name not in GROUPS:
        p.error(f"unknown NAME {name!r}; run `python -m experiments list`")
    members = GROUPS.get(name, (name,))
    try:
        seeds = parse_seeds(args.seeds, args.seed_list)
        overrides = {m: group_overrides(m, args.set, strict=name not in GROUPS) for m in members}
        unused = [item for item in args.set if not any(item in o for o in overrides.values())]
        if unused:
            raise ValueError(f"--set {unused[0]}: no experiment of {name} has this entry")
    except ValueError as e:
        sys.exit(f"python -m experiments {name}: {e}")
    t0 = time.time()
    for k, member in enumerate(members):
        if k:
            # each experiment's compiled programs go before the next one's come (their code's memory maps add up)
            from magic_jax import release_compiled

            release_compiled()
        out = args.out if name not in GROUPS or args.out is None else f"{args.out}/{member}"
        if name in GROUPS:
            print(f"== {member} ({len(seeds)} seeds)" if EXPERIMENTS[member].seeded else f"== {member}", flush=True)
        try:
            from magic_jax.report import compile_seconds

            compile_seconds(reset=True)
            t_member = time.time()
            run_experiment(member, seeds, overrides[member], out, args.show_config)
            c = compile_seconds()
            if not args.show_config:
                print(f"== {member}: {time.time() - t_member:.1f} s, of which compiling {c['total_s']:.1f} s "
                      f"({c['xla_compiles']} XLA compiles, {c['cache_hits']} from the compilation cache: trace "
                      f"{c['trace_s']:.1f} s, lowering {c['lowering_s']:.1f} s, XLA {c['xla_compile_s']:.1f} s)",
                      flush=True)
        except (ValueError, OSError, FloatingPointError) as e:
            # bad input (a config, a checkpoint, a log, an image), an unwritable or full disk, a diverged training:
            # one line naming what is wrong, no traceback (MAGIC_JAX_TRACEBACK=1 shows it)
            if os.environ.get("MAGIC_JAX_TRACEBACK"):
                raise
            sys.exit(f"python -m experiments {member}: {error_line(e)}")
    if name in GROUPS:
        print(f"== done in {time.time() - t0:.1f} s", flush=True)
    return 0
