"""`experiments.compile_log` sums a JAX_LOG_COMPILES log per experiment and program."""
import pytest

from experiments import compile_log

LOG = """== sim_study (40 seeds)
WARNING:jax._src.dispatch:Finished tracing + transforming loop for pjit in 0.5 sec
WARNING:jax._src.dispatch:Finished jaxpr to MLIR module conversion jit(loop) in 0.25 sec
WARNING:jax._src.dispatch:Finished XLA compilation of jit(loop) in 2.0 sec
WARNING:jax._src.dispatch:Finished tracing add for jit in 0.001 sec
WARNING:jax._src.dispatch:Finished jaxpr to MLIR module conversion jit(add) in 0.01 sec
WARNING:jax._src.dispatch:Finished XLA compilation of jit(add) in 0.02 sec
  in_distribution  pd   0.1 s  cumulative_error median 13.82
== tracked_baseline (40 seeds)
WARNING:jax._src.dispatch:Finished XLA compilation of jit(loop) in 3.0 sec
WARNING:jax._src.dispatch:Finished XLA compilation of jit(loop) in 1.5e+00 sec
== tracked_baseline: 5.0 s, of which compiling 4.5 s (2 XLA compiles)
WARNING:jax._src.dispatch:Finished XLA compilation of jit(report) in 0.5 sec
== done in 12.0 s
"""

ALONE = """WARNING:jax._src.dispatch:Finished XLA compilation of jit(loop) in 2.0 sec
== ackermann: 3.0 s, of which compiling 2.0 s (1 XLA compiles)
"""


def test_sums_per_experiment_and_program():
    parsed = compile_log.parse(LOG.splitlines())
    assert list(parsed) == ["sim_study", "tracked_baseline", "(outside any experiment)"]
    assert list(parsed["(outside any experiment)"]) == ["jit(report)"]   # after an experiment's last line
    loop = parsed["sim_study"]["jit(loop)"]
    assert loop == {"trace": 0.5, "lower": 0.25, "xla": 2.0, "compiles": 1}
    assert parsed["sim_study"]["jit(add)"]["compiles"] == 1
    assert parsed["sim_study"]["jit(add)"]["trace"] == pytest.approx(0.001)
    assert parsed["tracked_baseline"]["jit(loop)"]["xla"] == pytest.approx(4.5)
    assert parsed["tracked_baseline"]["jit(loop)"]["compiles"] == 2


def test_table_has_a_total_row(tmp_path, capsys):
    path = tmp_path / "eval.log"
    path.write_text(LOG)
    compile_log.main([str(path), "--top", "1"])
    out = capsys.readouterr().out
    sim = out.split("## tracked_baseline")[0]
    assert "| jit(loop) | 1 |" in sim and "| jit(add) |" not in sim     # --top 1: the largest program only
    assert "| **all** | 2 | 0.50 | 0.26 | 2.02 | 2.78 |" in sim          # ... and the total of both


def test_an_experiment_run_alone_is_named_by_its_last_line():
    parsed = compile_log.parse(ALONE.splitlines())
    assert list(parsed) == ["ackermann"] and parsed["ackermann"]["jit(loop)"]["compiles"] == 1
