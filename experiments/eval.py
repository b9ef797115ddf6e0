"""`make eval`: every evaluation of the project, over ``--seeds`` random seeds (40 by default).

Each experiment writes results/<experiment>/{summary.json, report.md} (and figures):

* sim_study: the paper's simulation study (in-distribution, night, adversarial), training Phi first
  with `make train`'s default job if no checkpoint exists;
* tracked_baseline: PD vs constant Phi, with and without adaptation, on the analytic tracked model.
"""
from __future__ import annotations

import argparse
import time

from experiments import sim_study, tracked_baseline
from experiments.cli import add_seed_args, seeds_from_args


def main(argv=None):
    p = argparse.ArgumentParser(description="Run every evaluation and print the tables.")
    add_seed_args(p)
    p.add_argument("--results", default="results", help="results folder")
    p.add_argument("--only", default=None, help="comma-separated subset: sim_study,tracked_baseline")
    args = p.parse_args(argv)
    seeds = seeds_from_args(p, args)
    experiments = {"sim_study": sim_study.run, "tracked_baseline": tracked_baseline.run}
    only = [x for x in args.only.split(",") if x] if args.only else list(experiments)
    unknown = sorted(set(only) - set(experiments))
    if unknown:
        raise SystemExit(f"--only: unknown experiments {unknown}; expected some of {list(experiments)}")
    t0 = time.time()
    for name in only:
        print(f"== {name} ({len(seeds)} seeds)", flush=True)
        experiments[name](seeds, out_dir=f"{args.results}/{name}")
    print(f"== done in {time.time() - t0:.1f} s; results under {args.results}/", flush=True)

if __name__ == "__main__":
    main()
