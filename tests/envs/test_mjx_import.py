"""MJX's import-time notices (its missing optional Warp backend) stay off stdout, where tools print JSON."""
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_importing_the_mjx_modules_prints_nothing_on_stdout():
    modules = ["envs.mjx_tracked", "envs.mjx_ackermann", "experiments.bench_mjx", "experiments.mjx_budget"]
    code = "; ".join(f"import {m}" for m in modules)
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""


def test_every_module_imports_mjx_through_envs_mjx_import():
    direct = re.compile(r"^\s*(from mujoco import [^#\n]*\bmjx\b|import mujoco\.mjx\b|from mujoco\.mjx[. ])", re.M)
    offenders = [str(p.relative_to(ROOT)) for d in ("magic_jax", "envs", "experiments", "tests")
                 for p in (ROOT / d).rglob("*.py") if p.name != "mjx_import.py" and direct.search(p.read_text())]
    assert offenders == []
