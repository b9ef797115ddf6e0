"""experiments.profile_compile: its trace summary and its bad input (the profile itself is a tool, not a test)."""
import gzip
import json

import pytest

from experiments import profile_compile


def test_compile_events_sums_complete_events_by_name(tmp_path):
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    events = [{"ph": "X", "name": "FusionCompiler::Compile", "dur": 1_500_000},
              {"ph": "X", "name": "FusionCompiler::Compile", "dur": 500_000},
              {"ph": "X", "name": "Codegen", "dur": 250_000},
              {"ph": "M", "name": "thread_name", "dur": 9_000_000}]
    with gzip.open(d / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    out = profile_compile.compile_events(str(tmp_path))
    assert out == {"FusionCompiler::Compile": (2.0, 2), "Codegen": (0.25, 1)}


def test_unknown_controller_is_a_value_error():
    with pytest.raises(ValueError, match="controller must be one of"):
        profile_compile.profile("no_such_controller", seeds=2, top=3)
