"""experiments.compare_summaries: what it calls equal, what it reports, and its exit code."""
import json
import math

import pytest

from experiments import compare_summaries


def _write(root, rel, obj):
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


SUMMARY = {"experiment": "x", "wall_s": 12.0, "compile": {"total_s": 3.0},
           "scenarios": {"a": {"controllers": {"pd": {"rmse": {"median": 0.25, "p25": float("nan")}}}}},
           "seeds": [0, 1, 2], "config": {"out": "/tmp/one"}}


def test_equal_trees_differ_only_in_timing_and_ignored_keys(tmp_path, capsys):
    other = json.loads(json.dumps(SUMMARY))
    other.update(wall_s=99.0, compile={"total_s": 1.0}, config={"out": "/tmp/two"})
    _write(tmp_path / "old", "e/summary.json", SUMMARY)
    _write(tmp_path / "new", "e/summary.json", other)
    assert compare_summaries.main([str(tmp_path / "old"), str(tmp_path / "new"), "--ignore", "out"]) == 0
    assert "0 differ" in capsys.readouterr().out
    # without --ignore the path is a difference
    assert compare_summaries.main([str(tmp_path / "old"), str(tmp_path / "new")]) == 1


def test_a_last_bit_change_is_found_and_rtol_accepts_it(tmp_path):
    other = json.loads(json.dumps(SUMMARY))
    other["scenarios"]["a"]["controllers"]["pd"]["rmse"]["median"] = 0.25 * (1 + 1e-9)
    _write(tmp_path / "old", "summary.json", SUMMARY)
    _write(tmp_path / "new", "summary.json", other)
    out = compare_summaries.compare_trees(str(tmp_path / "old"), str(tmp_path / "new"))
    ((r, rel, path, x, y),) = out["differing"]
    assert path == "scenarios/a/controllers/pd/rmse/median" and r == pytest.approx(1e-9, rel=1e-3)
    assert not compare_summaries.compare_trees(str(tmp_path / "old"), str(tmp_path / "new"), rtol=1e-6)["differing"]


def test_relative_difference_treats_nan_and_infinities_as_values():
    assert compare_summaries.relative_difference(float("nan"), float("nan")) == 0.0
    assert compare_summaries.relative_difference(math.inf, math.inf) == 0.0
    assert compare_summaries.relative_difference(float("nan"), 1.0) == math.inf
    assert compare_summaries.relative_difference(2.0, 1.0) == 0.5


def test_a_missing_file_fails_and_bad_input_is_a_clear_error(tmp_path, capsys):
    _write(tmp_path / "old", "e/summary.json", SUMMARY)
    (tmp_path / "new").mkdir()
    assert compare_summaries.main([str(tmp_path / "old"), str(tmp_path / "new")]) == 1
    assert "missing: e/summary.json" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        compare_summaries.main([str(tmp_path / "old"), str(tmp_path / "nope")])
    assert "is not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare_summaries.main([str(tmp_path / "new"), str(tmp_path / "old")])
    assert "no summary*.json" in capsys.readouterr().err
