"""The experiments' shared --seeds / --seed-list handling (`experiments.cli`)."""
import argparse

import pytest

from experiments.cli import add_seed_args, parse_seeds, seeds_from_args


def test_seeds_count_and_list():
    assert parse_seeds(3) == [0, 1, 2]
    assert parse_seeds(40, "5, 7,11") == [5, 7, 11]     # the list wins over the count


@pytest.mark.parametrize("seeds, seed_list, match", [
    (0, None, "--seeds must be in"),
    (-2, None, "--seeds must be in"),
    (40, "1,x", "comma-separated integers"),
    (40, " , ", "holds no seeds"),
    (40, "3,-1", r"\[0, 2\*\*32\)"),
    (40, "0,4294967296", r"\[0, 2\*\*32\)"),
    (40, "2,2", "repeats"),
])
def test_bad_seeds_raise_value_error(seeds, seed_list, match):
    with pytest.raises(ValueError, match=match):
        parse_seeds(seeds, seed_list)


def test_cli_error_is_a_usage_message_not_a_traceback(capsys):
    p = argparse.ArgumentParser(prog="exp")
    add_seed_args(p)
    with pytest.raises(SystemExit) as e:
        seeds_from_args(p, p.parse_args(["--seeds", "0"]))
    assert e.value.code == 2
    assert "--seeds must be in [1, 2**32], got 0" in capsys.readouterr().err
    assert seeds_from_args(p, p.parse_args(["--seed-list", "4,2"])) == [4, 2]
