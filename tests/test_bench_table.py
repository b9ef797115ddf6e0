"""`experiments.bench_table`: BENCHMARKS.md's closed-loop rows come from a summary.json, and a summary without
bench_rollout records is a clear error."""
import pytest

from experiments.bench_table import closed_loop_rows, table


def _summary():
    jax_row = {"bench": "closed_loop", "phi": "dnn", "batch": 1024, "impl": "jax", "closed_loop_steps_per_s": 965507.3,
               "jax_over_numpy": 4.605, "compile_s": 6.1, "roofline_flops_per_step": 105825.1,
               "roofline_steps_per_s": 1535976.3, "roofline_fraction": 0.6286, "load_avg_1m": 1.65}
    numpy_row = {"bench": "closed_loop", "phi": "dnn", "batch": 1024, "impl": "numpy",
                 "closed_loop_steps_per_s": 209672.7, "roofline_fraction": 0.137, "load_avg_1m": 1.65}
    only_jax = dict(jax_row, phi="constant", batch=4)
    del only_jax["jax_over_numpy"]
    peaks = {"bench": "peaks", "matmul_gflops": 162.5, "copy_gbs": 52.0}
    return {"command": "python -m experiments bench", "started_utc": "2026-12-18T16:48:23Z", "device": "cpu",
            "versions": {"jax": "0.10.2"}, "env": {"MAGIC_JAX_YNN_FUSIONS": "0"},
            "benchmarks": {"bench_rollout": {"records": [peaks, jax_row, numpy_row, only_jax]}}}


def test_one_row_per_jax_record_with_its_numpy_partner():
    rows = closed_loop_rows(_summary())
    assert rows[0] == ("| DNN Phi | 1024 | 965,507 | 209,673 | 4.61x | 6 | 105,825 | 1,535,976 | 62.9 % | 1.6 |")
    assert rows[1].startswith("| constant Phi | 4 | 965,507 | - | - |")
    assert len(rows) == 2


def test_the_table_names_the_run_and_its_settings():
    text = table(_summary())
    assert "python -m experiments bench" in text and "MAGIC_JAX_YNN_FUSIONS" in text and "matmul 162 GFLOP/s" in text


def test_a_summary_without_the_closed_loop_bench_is_a_clear_error():
    with pytest.raises(ValueError, match="no bench_rollout records"):
        closed_loop_rows({"benchmarks": {"bench_training": {}}})


def test_make_bench_measures_training_at_k_70_alone_on_several_cpu_devices():
    from experiments.cli import bench_args

    assert bench_args("bench_training", "cpu", 1) == ["--skip-train"]
    assert bench_args("bench_training", "cpu", 2) == ["--skip-train", "--ks", "70"]
    assert bench_args("bench_training", "gpu", 4) == ["--skip-train"]
    assert bench_args("bench_rollout", "cpu", 2) == []
