"""`experiments.bench_scaling` on 4 CPU devices (``MAGIC_JAX_CPU_DEVICES=4``): the sweep on one device and on all
agree bit for bit. Speeds on 4 devices sharing this machine's cores mean nothing; the command is what runs on several
GPUs. Its training half (``train_scaling``) is left out here (``--skip-train``, 25 s of the suite's 10 minutes):
that data-parallel training follows the one-device loss curve is asserted by
``tests/test_cpu_devices.py::test_meta_training_on_four_cpu_devices_is_data_parallel_with_the_same_loss_curve``."""
import json
import os
import subprocess
import sys

import pytest

from tests.conftest import with_test_xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_scaling_bench_runs_on_four_cpu_devices():
    # MAGIC_JAX_SMALL_OPS=1, as make bench and the GPU batch run it: then the sweep on 4 devices is bit-identical to
    # one device. (With the products as written, this size gives 3 of 32 runs 1.2e-7 apart: BENCHMARKS.md.)
    env = dict(os.environ, JAX_PLATFORMS="cpu", MAGIC_JAX_CPU_DEVICES="4", MAGIC_JAX_SMALL_OPS="1")
    env.pop("XLA_FLAGS", None)
    if with_test_xla_flags():   # the suite's XLA flags (tests/conftest.py), without the caller's others
        env["XLA_FLAGS"] = with_test_xla_flags()
    cmd = [sys.executable, "-m", "experiments.bench_scaling", "--points", "8", "--seeds", "4", "--steps", "100",
           "--runs-per-device", "8", "--skip-train"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = {r["bench"]: r for r in map(json.loads, p.stdout.strip().splitlines())}
    sweep = rows["sweep_scaling"]
    assert "train_scaling" not in rows
    assert sweep["devices"] == 4 and sweep["one"]["n_devices"] == 1 and sweep["all"]["n_devices"] == 4
    assert sweep["one"]["chunks"] == 4 and sweep["all"]["chunks"] == 1      # 2 points (8 runs) per device per chunk
    assert sweep["one"]["finite"] and sweep["all"]["finite"]
    assert sweep["env"]["MAGIC_JAX_SMALL_OPS"] == "1"
    assert sweep["bit_identical"] and sweep["max_rel_difference"] == 0.0


@pytest.mark.parametrize("arg", ["--points=0", "--seeds=-1", "--train-k=0"])
def test_bad_sizes_are_clear_errors(arg):
    from experiments import bench_scaling

    with pytest.raises(ValueError, match="must be >= 1"):
        bench_scaling.main([arg, "--skip-train", "--skip-sweep"])
