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


def test_json_lines_of_bench_rollout_give_the_same_rows_and_the_sweep_rows(tmp_path, capsys):
    import json

    from experiments.bench_table import main, summary_from_jsonl, sweep_rows

    records = _summary()["benchmarks"]["bench_rollout"]["records"]
    sweep = {"bench": "sweep", "phi": "dnn", "points": 1000, "seeds": 40, "steps": 1200, "device": "gpu:H100",
             "first": {"wall_s": 12.74, "closed_loop_steps_per_s": 3.77e6},
             "again": {"wall_s": 1.1535, "compute_s": 0.8383, "host_s": 0.3152, "closed_loop_steps_per_s": 41612169.5}}
    path = tmp_path / "rollout.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in [*records, sweep]) + "\n\n")
    summary = summary_from_jsonl([str(path)])
    assert closed_loop_rows(summary) == closed_loop_rows(_summary())
    assert sweep_rows(summary) == ["| DNN Phi | 1000 x 40 x 1200 | 12.74 s | 1.15 s | 0.84 s | 0.32 s | 41,612,170 |"]
    main(["--jsonl", str(path)])
    assert "| DNN Phi | 1000 x 40 x 1200 |" in capsys.readouterr().out
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"bench": "peaks"}\nnot json\n')
    with pytest.raises(SystemExit):
        main(["--jsonl", str(bad)])
    assert "bad.jsonl line 2 is not a JSON record" in capsys.readouterr().err
    bad.write_text('{"bench": "peaks"}\n[1, 2]\n')
    with pytest.raises(SystemExit):
        main(["--jsonl", str(bad)])
    assert "bad.jsonl line 2 is not a JSON record (an object)" in capsys.readouterr().err
    no_rollout = tmp_path / "summary.json"
    no_rollout.write_text(json.dumps({"benchmarks": {"bench_training": {}}}))
    with pytest.raises(SystemExit):
        main([str(no_rollout)])
    assert "no bench_rollout records" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([])
