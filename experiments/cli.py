"""Command-line pieces every experiment shares: ``--seeds N`` / ``--seed-list a,b,c``."""
from __future__ import annotations

import argparse


def add_seed_args(parser: argparse.ArgumentParser, default: int = 40) -> None:
    parser.add_argument("--seeds", type=int, default=default, help=f"number of seeds: 0..N-1 (default {default})")
    parser.add_argument("--seed-list", type=str, default=None,
                        help="comma-separated explicit seeds, e.g. 3,7,11 (overrides --seeds)")


def parse_seeds(seeds: int, seed_list: str | None = None) -> list[int]:
    """The seed list of ``--seeds`` / ``--seed-list``; ``ValueError`` for none, negatives, repeats or non-integers."""
    if seed_list is not None:
        parts = [s.strip() for s in seed_list.split(",") if s.strip()]
        try:
            out = [int(s) for s in parts]
        except ValueError:
            raise ValueError(f"--seed-list must be comma-separated integers, got {seed_list!r}") from None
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


def seeds_from_args(parser: argparse.ArgumentParser, args) -> list[int]:
    """``parse_seeds`` for parsed args; a bad value ends the program with argparse's usage message."""
    try:
        return parse_seeds(args.seeds, args.seed_list)
    except ValueError as e:
        parser.error(str(e))
