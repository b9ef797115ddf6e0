"""Faults (issue 15, item 3): kill -9 during training resumes bit-identically, writes are atomic, and a
read-only or full results folder gives one clear error line."""
import errno
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from magic_jax import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def write_tiny_log(path: str) -> None:
    """A driving log of the shape ``kill_train.TINY`` collects (1 trajectory x 3000 steps of dt 0.05, x, u and y in
    R^2, 40 texture features), made with NumPy: terrains held 5 s (one feature vector each, plus 5 % jitter), inputs
    held 1 s, x a low-passed input and y = (eta(terrain) - 1) x u + noise, so training learns something. Collecting
    it on the world (what every run would otherwise do first) compiles the world and the texture encoder."""
    from magic_jax import dataset

    rng = np.random.default_rng(3)
    T, F = 3000, 40
    terrain = np.repeat(rng.integers(0, 3, T // 100), 100)
    E = rng.normal(size=(3, F))[terrain] + 0.05 * rng.normal(size=(T, F))
    u = np.repeat(rng.uniform([0.0, -1.0], [1.0, 1.0], (T // 20, 2)), 20, axis=0)
    x = np.zeros((T, 2))
    for t in range(1, T):
        x[t] = x[t - 1] + 0.05 * (u[t - 1] - x[t - 1])
    y = (np.array([0.7, 1.0, 0.4])[terrain] - 1.0)[:, None] * u + 0.01 * rng.normal(size=(T, 2))
    log = dataset.DrivingLog(x=x[None].astype(np.float32), u=u[None].astype(np.float32),
                             E=E[None].astype(np.float32), y=y[None].astype(np.float32),
                             lengths=np.array([T], np.int32), dt=0.05)
    dataset.save_log(path, log)


@pytest.mark.slow
def test_kill_9_during_training_resumes_bit_identically(tmp_path):
    """The short version of ``tests/kill_train.py`` (which lands 20 kills anywhere): two SIGKILLs, each within
    1 s of a complete checkpoint existing, then a run that completes and must equal the uninterrupted one. Every
    run trains on one log written beforehand (``write_tiny_log``); kills in the collection are kill_train.py's."""
    from tests import kill_train

    write_tiny_log(str(tmp_path / "log.npz"))
    rc = kill_train.main(["--kills", "2", "--after-checkpoint", "1", "--checkpoint-delay", "1.0", "--no-twin",
                          "--seed", "3",
                          "--log", str(tmp_path / "log.npz"), "--workdir", str(tmp_path / "work")])
    assert rc == 0


def test_compare_sees_a_one_bit_difference():
    import numpy as np

    from tests.kill_train import compare

    a = {"step": 40, "arrays": {"w": np.array([1.0, 2.0], np.float32)}, "summary": "{}"}
    b = {"step": 40, "arrays": {"w": np.array([1.0, np.nextafter(np.float32(2.0), np.float32(3.0))])}, "summary": "{}"}
    assert compare(a, a) == [] and compare(a, b) and compare(a, {**a, "summary": "{ }"})


def test_interrupted_write_keeps_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    report.atomic_write_text(str(path), '{"old": true}\n')

    def boom(fd):
        raise KeyboardInterrupt   # a kill mid-write, as the writer sees it

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        report.atomic_write_text(str(path), '{"new": true, "long": "' + "x" * 100_000 + '"}\n')
    assert path.read_text() == '{"old": true}\n'
    assert os.listdir(tmp_path) == ["summary.json"]      # no temporary file left behind


def test_full_disk_is_one_clear_error(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=r"cannot write .*summary.json: No space left on device"):
        report.write_summary(str(tmp_path), {"x": 1})
    assert os.listdir(tmp_path) == []

    from experiments import cli

    def run(*a, **k):
        report.atomic_write_text(str(tmp_path / "report.md"), "x")

    monkeypatch.setattr(cli, "run_experiment", run)
    with pytest.raises(SystemExit) as e:
        cli.main(["tracked_baseline", "--seeds", "2"])
    assert str(e.value) == (f"python -m experiments tracked_baseline: cannot write {tmp_path}/report.md: "
                            f"No space left on device")


def _unprivileged():
    """Command prefix under which chmod is obeyed: none for a normal user; for root, setpriv without the
    capabilities that let root write anywhere."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: a read-only folder cannot be made")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner"]


@pytest.mark.slow
@pytest.mark.parametrize("argv, where", [
    (["train", "--set", "out={ro}/ckpt"], "config entry out '{ro}/ckpt'"),
    (["tracked_baseline", "--seeds", "2", "--out", "{ro}/tb"], "--out '{ro}/tb'"),
])
def test_read_only_results_folder_is_one_clear_line_before_any_work(tmp_path, argv, where):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        cmd = _unprivileged() + [sys.executable, "-m", "experiments"] + [a.format(ro=ro) for a in argv]
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    finally:
        ro.chmod(0o755)
    name = argv[0]
    assert p.returncode == 1
    assert p.stderr.strip() == f"python -m experiments {name}: {where.format(ro=ro)} is not writable: Permission denied"
    assert "Traceback" not in p.stderr and p.stdout == ""
    assert os.listdir(ro) == []
