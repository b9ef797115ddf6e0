"""MuJoCo MJX, imported with what its import prints sent to stderr.

``mujoco.mjx`` tries its optional Warp backend at import time and, where Warp is not installed (this project does
not use it), prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout (mujoco-mjx
3.17.0, ``mujoco/mjx/warp/__init__.py``). Tools that print JSON lines or tables on stdout (``experiments.bench_mjx``,
``experiments.mjx_budget``) would carry those lines into their output, so every module of this project imports MJX
from here: ``from envs.mjx_import import mjx``. Nothing else changes; the lines still reach the terminal, on stderr.
"""
from __future__ import annotations

import contextlib
import sys

with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx

__all__ = ["mjx"]
