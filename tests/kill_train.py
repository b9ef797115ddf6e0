"""Fault injection for ``python -m experiments train``: kill -9 it at random moments, rerun, and check that the
run resumes from its last complete checkpoint and ends bit-identical to an uninterrupted run (issue 15, item 3).

    python tests/kill_train.py [--kills 20] [--seed 0] [--workdir DIR] [--after-checkpoint 0.5]

A tiny config (``TINY``, a few seconds a run once compiled) is trained once uninterrupted; then, in the same
folder (so every recorded path is the same), episodes start from nothing and are killed with SIGKILL after a
random delay, again and again, until a run completes; each completed episode is compared with the
uninterrupted run: the final checkpoint's parameters, optimiser state, theta_r and converged theta to the bit,
and summary.json byte for byte once its timing and device fields are removed (`magic_jax.report.
without_timing`). Kills land anywhere: while importing, collecting the driving log, compiling, training,
saving a checkpoint or writing the summary. Every run after a kill must start (no partial checkpoint may be
taken for a complete one) and report the step it resumes from, which must be a step that was complete.
A persistent compilation cache keeps each rerun to seconds; it does not change what is computed.
Prints one line per run and a final tally; exits nonzero on any mismatch.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:              # run as a script: import this checkout's magic_jax, not an installed one
    sys.path.insert(0, ROOT)

TINY = ["world.encoder=texture", "collector.num_steps=3000", "train.steps=40", "train.hidden=[16,16]",
        "train.batch_windows=32", "train.window_max_s=5.0", "train.chunk_s=10.0", "train.chunks_per_step=2",
        "train.log_every=5", "train.eval_every=10", "train.checkpoint_every=5", "train.val_windows=16"]


def command(run_dir: str, log: str | None = None) -> list:
    sets = TINY + [f"data={log or run_dir + '/log.npz'}", f"out={run_dir}/ckpt", f"results={run_dir}/results"]
    return [sys.executable, "-m", "experiments", "train", *[a for s in sets for a in ("--set", s)]]


def environment(cache_dir: str) -> dict:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache_dir, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def complete_steps(ckpt_dir: str) -> list:
    """Step folders orbax has finalised (a name that is only digits)."""
    if not os.path.isdir(ckpt_dir):
        return []
    return sorted(int(d) for d in os.listdir(ckpt_dir) if d.isdigit())


def final_state(run_dir: str) -> dict:
    """The final checkpoint as NumPy arrays (model and train state) and summary.json without timing fields."""
    import orbax.checkpoint as ocp

    from magic_jax.report import without_timing

    ckpt = os.path.join(run_dir, "ckpt")
    step = max(complete_steps(ckpt))
    with ocp.StandardCheckpointer() as c:
        model = c.restore(os.path.join(ckpt, str(step), "model"))
        state = c.restore(os.path.join(ckpt, str(step), "state"))
    import jax

    flat = {f"model{jax.tree_util.keystr(k)}": np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(model)}
    flat.update({f"state{jax.tree_util.keystr(k)}": np.asarray(v)
                 for k, v in jax.tree_util.tree_leaves_with_path(state)})
    with open(os.path.join(run_dir, "results", "summary.json")) as f:
        summary = json.dumps(without_timing(json.load(f)), indent=1, sort_keys=True)
    return {"step": step, "arrays": flat, "summary": summary}


def compare(ref: dict, got: dict) -> list:
    """What differs between two ``final_state``s (empty: bit-identical)."""
    bad = []
    if ref["step"] != got["step"]:
        bad.append(f"final step {got['step']} != {ref['step']}")
    if set(ref["arrays"]) != set(got["arrays"]):
        bad.append(f"checkpoint leaves differ: {sorted(set(ref['arrays']) ^ set(got['arrays']))}")
    for k in sorted(set(ref["arrays"]) & set(got["arrays"])):
        a, b = ref["arrays"][k], got["arrays"][k]
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            bad.append(f"{k} differs (max |diff| {np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))})")
    if ref["summary"] != got["summary"]:
        bad.append("summary.json (without timing fields) differs")
    return bad


def run_once(cmd, env, log_path, kill_after: float | None, armed=lambda: True):
    """Run ``cmd``; SIGKILL it ``kill_after`` s after ``armed()`` first holds (polled every 10 ms; at once when
    it holds at the start). Returns (killed, returncode, wall_s, output)."""
    t0 = time.monotonic()
    with open(log_path, "w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
        killed, t_armed = False, None
        while proc.poll() is None:
            if kill_after is not None and t_armed is None and armed():
                t_armed = time.monotonic()
            if t_armed is not None and time.monotonic() - t_armed >= kill_after:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                killed = True
                break
            time.sleep(0.01)
    with open(log_path) as f:
        return killed, proc.returncode, time.monotonic() - t0, f.read()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=20, help="SIGKILLs to land in all (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random kill times")
    p.add_argument("--workdir", default=None, help="scratch folder (default: a new temporary one, removed after)")
    p.add_argument("--max-delay", type=float, default=None,
                   help="kill delays are uniform in [0, this] s (default: the uninterrupted rerun's wall time)")
    p.add_argument("--log", default=None,
                   help="one driving log for every run (collected by the first; default: each episode collects "
                        "its own, so kills also land in the collection)")
    p.add_argument("--after-checkpoint", type=float, default=0.5, metavar="FRACTION",
                   help="the fraction of kills whose delay counts from the first checkpoint the run completes "
                        "(uniform in [0, --checkpoint-delay] s), so they land in training or saving; the others "
                        "count from the start (default 0.5)")
    p.add_argument("--checkpoint-delay", type=float, default=2.0,
                   help="the longest delay of a kill counted from a checkpoint (default 2 s)")
    p.add_argument("--no-twin", action="store_true", help="skip the second uninterrupted run")
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    work = args.workdir or tempfile.mkdtemp(prefix="kill_train_")
    os.makedirs(work, exist_ok=True)
    env = environment(os.path.join(work, "jax_cache"))
    run_dir = os.path.join(work, "run")
    failures, kills, episodes, resumed_from = [], 0, 0, []

    # the uninterrupted run, in the folder every episode will use (so recorded paths agree), then moved aside
    shutil.rmtree(run_dir, ignore_errors=True)
    _, rc, wall, out = run_once(command(run_dir, args.log), env, os.path.join(work, "reference.log"), None)
    if rc != 0:
        print(out)
        print(f"the uninterrupted run failed (exit {rc})")
        return 1
    ref = final_state(run_dir)
    shutil.rmtree(run_dir)
    warm = wall
    if not args.no_twin:
        _, rc, warm, _ = run_once(command(run_dir, args.log), env, os.path.join(work, "reference2.log"), None)
        if rc != 0 or compare(ref, final_state(run_dir)):
            print(f"a second uninterrupted run differs from the first: {compare(ref, final_state(run_dir))}")
            return 1
        shutil.rmtree(run_dir)
    max_delay = args.max_delay or warm
    print(f"uninterrupted: {wall:.1f} s cold, {warm:.1f} s {'again ' if not args.no_twin else ''}(a second "
          f"uninterrupted run {'skipped' if args.no_twin else 'bit-identical'}); final step {ref['step']}; "
          f"kill delays uniform in [0, {max_delay:.1f}] s", flush=True)
    ckpt_dir = os.path.join(run_dir, "ckpt")

    n = 0
    while kills < args.kills:
        episodes += 1
        while True:             # one episode: from nothing, killed until a run completes
            n += 1
            before = complete_steps(os.path.join(run_dir, "ckpt"))
            after_ckpt = rng.random() < args.after_checkpoint
            delay = rng.uniform(0.0, args.checkpoint_delay if after_ckpt else max_delay)
            delay = delay if kills < args.kills else None
            armed = ((lambda before=before: bool(set(complete_steps(ckpt_dir)) - set(before)))
                     if after_ckpt else (lambda: True))
            killed, rc, wall, out = run_once(command(run_dir, args.log), env, os.path.join(work, f"run{n:03d}.log"),
                                             delay, armed)
            m = re.search(r"resuming from .* step (\d+)", out)
            start = int(m.group(1)) if m else None
            if start is not None:
                resumed_from.append(start)
                if start not in before:
                    failures.append(f"run {n} resumed from step {start}, not a complete step before it ({before})")
            if killed:
                kills += 1
                when = f" ({delay:.2f} s after a new checkpoint)" if after_ckpt else ""
                print(f"run {n:3d}: killed after {wall:5.2f} s{when} (resumed from {start}); complete steps now "
                      f"{complete_steps(os.path.join(run_dir, 'ckpt'))}", flush=True)
                continue
            if rc != 0:
                failures.append(f"run {n} exited {rc} after a kill:\n{out[-3000:]}")
                print(f"run {n:3d}: FAILED with exit {rc}", flush=True)
                break
            bad = compare(ref, final_state(run_dir))
            print(f"run {n:3d}: completed in {wall:5.2f} s (resumed from {start}); episode {episodes} "
                  f"{'bit-identical to the uninterrupted run' if not bad else 'DIFFERS: ' + '; '.join(bad)}",
                  flush=True)
            failures += [f"episode {episodes}: {b}" for b in bad]
            break
        shutil.rmtree(run_dir, ignore_errors=True)
    print(f"{kills} kills over {n} runs in {episodes} episodes; resumed {len(resumed_from)} times "
          f"(from steps {sorted(set(resumed_from))}); {len(failures)} failures")
    for f in failures:
        print("FAIL:", f)
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
