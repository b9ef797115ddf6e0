"""Determinism (issue 15, item 5): the same command and seeds give a byte-identical summary.json apart from the
timing and device fields (`magic_jax.report.TIMING_KEYS`), across two runs and after a resume. Training's
resume is checked the same way, across processes, by tests/test_faults.py (tests/kill_train.py)."""
import json
import os

import pytest

from experiments import sweep as sw
from magic_jax.report import TIMING_KEYS, without_timing
from tests.test_sweep_cli import toy  # noqa: F401 - the toy sweep target (a fixture)


def differing_paths(a, b, path=()):
    """Every path (tuple of keys/indices) where two JSON-like values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [path + (k,) for k in set(a) ^ set(b)]
        for k in set(a) & set(b):
            out += differing_paths(a[k], b[k], path + (k,))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [p for i, (x, y) in enumerate(zip(a, b)) for p in differing_paths(x, y, path + (i,))]
    return [] if a == b else [path]


def _summary_bytes(out):
    with open(os.path.join(out, "summary.json"), "rb") as f:
        return f.read()


@pytest.mark.slow
def test_two_runs_and_a_resume_agree_byte_for_byte_but_for_timing(toy, tmp_path):  # noqa: F811
    cfg = toy.replace(axes={"gains.Q": [0.01, 1.0], "gains.R": [0.1, 1.0]}, controllers=("pd", "constant_phi"),
                      chunk_points=2)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    sw.run([0, 1, 2], cfg, out_dir=a, verbose=False, figures=False)
    sw.run([0, 1, 2], cfg, out_dir=b, verbose=False, figures=False)
    # a resume: a chunk of one controller and the results are lost (a kill before they were written)
    chunks = os.path.join(b, "chunks", "constant_phi")
    lost = max(f for f in os.listdir(chunks) if f.endswith(".npz"))
    os.remove(os.path.join(chunks, lost))
    os.remove(os.path.join(b, "summary.json"))
    with open(os.path.join(b, "report.md"), "w") as f:
        f.write("truncated")
    resumed = sw.run([0, 1, 2], cfg, out_dir=b, verbose=False, figures=False)
    assert resumed["sweep"]["throughput"]["by_controller"]["constant_phi"]["chunks_computed"] == 1
    assert resumed["sweep"]["throughput"]["by_controller"]["pd"]["chunks_computed"] == 0
    sa, sb = json.loads(_summary_bytes(a)), json.loads(_summary_bytes(b))
    # the only differences are timing fields (chunks computed this run, seconds, rates) ...
    diff = differing_paths(sa, sb)
    assert diff and all(any(k in TIMING_KEYS for k in p) for p in diff), diff
    # ... so without them the files are the same bytes
    assert json.dumps(without_timing(sa), indent=2) == json.dumps(without_timing(sb), indent=2)


def test_without_timing_drops_exactly_the_timing_keys():
    s = {"device": "cpu", "config": {"wall_s": 1.0, "seed": 3}, "history": [{"step": 5, "loss": 1.0, "wall_s": 2.0,
                                                                            "windows_per_s": 9.0}],
         "sweep": {"best": {"pd": 1}, "throughput": {"runs_per_s": 3.0}}}
    assert without_timing(s) == {"config": {"seed": 3}, "history": [{"step": 5, "loss": 1.0}],
                                 "sweep": {"best": {"pd": 1}}}
    assert differing_paths({"a": [1, {"b": 2}]}, {"a": [1, {"b": 3}]}) == [("a", 1, "b")]
