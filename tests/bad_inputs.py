"""Try bad inputs through ``python -m experiments`` and print what each one says (issue 15, item 2).

    python tests/bad_inputs.py [--table VALIDATION_TABLE.md] [--only SUBSTRING] [--jobs 3] [--timeout 120]

Every case runs the real CLI in a subprocess (cwd: this checkout) on files made in a scratch folder: a small
driving log, a log holding NaN, a checkpoint of another feature dimension, a pickle, tiny and grey images.
A case passes when the command exits nonzero within the timeout with one line on stderr that names the input,
and no traceback; the table lists every input with the line it gave. Exits nonzero if any case fails.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import os
import pickle
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

TINY_TRAIN = ["train.steps=2", "train.hidden=[8,8]", "train.batch_windows=8", "train.window_max_s=5.0",
              "train.chunk_s=10.0", "train.chunks_per_step=1", "train.val_windows=8", "train.log_every=1",
              "train.eval_every=1", "train.checkpoint_every=1"]


def make_files(d: str) -> dict:
    """The scratch inputs: {name: path}."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from PIL import Image

    from magic_jax import checkpoint as ck
    from magic_jax import dataset, networks

    f = {}
    log = dataset.synthetic_log(jax.random.key(0), num_trajectories=1, num_steps=400, feature_dim=40)[0]
    f["log"] = os.path.join(d, "short_log.npz")          # 20 s at dt 0.05
    dataset.save_log(f["log"], log)
    f["nan_log"] = os.path.join(d, "nan_log.npz")
    np.savez(f["nan_log"], **{k: np.load(f["log"])[k] for k in ("u", "E", "y", "lengths", "__metadata__")},
             x=np.full_like(np.load(f["log"])["x"], np.nan))
    f["pickle"] = os.path.join(d, "evil.npz")
    with open(f["pickle"], "wb") as fh:
        pickle.dump({"x": [1, 2, 3]}, fh)
    f["text"] = os.path.join(d, "notes.png")
    with open(f["text"], "w") as fh:
        fh.write("not an image\n")
    f["tiny_png"] = os.path.join(d, "tiny.png")
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(f["tiny_png"])
    basis = networks.init_mlp_basis(jax.random.key(1), n=2, m=2, n_theta=4, x_dim=2, feature_dim=7, hidden=(8,))
    f["ckpt_fd7"] = os.path.join(d, "ckpt_feature_dim_7")
    c = ck.TrainCheckpointer(f["ckpt_fd7"], {"train_config": {}})
    c.save(1, {"a": jnp.zeros(2)}, [], basis, np.ones(4), np.ones(4))
    c.close()
    car = networks.init_mlp_basis(jax.random.key(1), n=3, m=2, n_theta=4, x_dim=3, feature_dim=40, hidden=(8,))
    f["ckpt_car"] = os.path.join(d, "ckpt_car")
    c = ck.TrainCheckpointer(f["ckpt_car"], {"train_config": {}})
    c.save(1, {"a": jnp.zeros(2)}, [], car, np.ones(4), np.ones(4))
    c.close()
    f["out"] = os.path.join(d, "out")
    f["file_as_dir"] = f["text"] + "/results"
    return f


def cases(f: dict) -> list:
    """(what is wrong, argv after ``python -m experiments``)."""
    train = lambda *sets: ["train", *[a for s in (*TINY_TRAIN, f"out={f['out']}/ck", f"results={f['out']}/tr",  # noqa: E731
                                                  *sets) for a in ("--set", s)]]
    sim = lambda *sets: ["sim_study", "--seeds", "2", "--out", f["out"] + "/sim",  # noqa: E731
                         *[a for s in sets for a in ("--set", s)]]
    tb = lambda *sets: ["tracked_baseline", "--seeds", "2", "--out", f["out"] + "/tb",  # noqa: E731
                        *[a for s in sets for a in ("--set", s)]]
    return [
        ("unknown experiment name", ["sim_stduy"]),
        ("no seeds (--seeds 0)", ["tracked_baseline", "--seeds", "0"]),
        ("empty seed list", ["tracked_baseline", "--seed-list", ","]),
        ("non-integer seed", ["tracked_baseline", "--seed-list", "1,two"]),
        ("negative seed", ["tracked_baseline", "--seed-list", "-3"]),
        ("repeated seeds", ["tracked_baseline", "--seed-list", "4,4"]),
        ("--set without =", tb("gains.R")),
        ("unknown config entry", tb("gains.RR=1.0")),
        ("wrong type (string for a float)", tb("gains.R=abc")),
        ("NaN gain", tb("gains.R=NaN")),
        ("negative gain", tb("gains.R=-1.0")),
        ("zero duration", tb("duration_s=0")),
        ("negative control period", tb("dt=-0.05")),
        ("unknown adaptation law", tb("adaptation.law=kalman")),
        ("reference range of the wrong length", tb("reference.v_range=[1.0]")),
        ("map shape of the wrong length", tb("map_shape=[120]")),
        ("eta of the wrong length (3 terrains)", tb("eta=[0.7,1.0]")),
        ("unknown vehicle", train("vehicle=boat", f"data={f['log']}")),
        ("zero training steps", train("train.steps=0", f"data={f['log']}")),
        ("training window longer than the log", train(f"data={f['log']}", "train.window_max_s=60.0",
                                                       "train.chunk_s=60.0")),
        ("unknown training formulation", train("train.formulation=magic", f"data={f['log']}")),
        ("driving log is a pickle", train(f"data={f['pickle']}")),
        ("driving log holds NaN", train(f"data={f['nan_log']}")),
        ("unknown encoder", train("world.encoder=clip", f"data={f['out']}/new_log.npz")),
        ("terrain image file missing", train("world.images=[\"/nonexistent/sand.png\",\"grass\",\"ice\"]",
                                             f"data={f['out']}/new_log2.npz")),
        ("terrain image file is text", train(f"world.images=[\"{f['text']}\",\"grass\",\"ice\"]",
                                             f"data={f['out']}/new_log3.npz")),
        ("terrain image of 4 x 4 pixels", train(f"world.images=[\"{f['tiny_png']}\",\"grass\",\"ice\"]",
                                                f"data={f['out']}/new_log4.npz")),
        ("checkpoint of another feature dimension", sim(f"checkpoint={f['ckpt_fd7']}")),
        ("checkpoint of another vehicle (n = 3)", sim(f"checkpoint={f['ckpt_car']}")),
        ("checkpoint is a pickle file", sim(f"checkpoint={f['pickle']}")),
        ("results folder under a file", ["tracked_baseline", "--seeds", "2", "--out", f["file_as_dir"]]),
        ("sweep of an unknown target", ["sweep", "--set", "target=nope"]),
        ("sweep with no axes", ["sweep", "--set", "axes={}"]),
        ("sweep of an unknown controller", ["sweep", "--set", "controllers=[\"lqr\"]"]),
        ("unknown benchmark", ["bench", "--only", "bench_nothing"]),
    ]


def run_case(argv, timeout):
    t0 = time.monotonic()
    try:
        p = subprocess.run([sys.executable, "-m", "experiments", *argv], cwd=ROOT, capture_output=True, text=True,
                           timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return None, "", f"(still running after {timeout} s: no early check)", time.monotonic() - t0
    return p.returncode, p.stdout, p.stderr, time.monotonic() - t0


def verdict(rc, err) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    if rc is None:
        return "TIMEOUT"
    if rc == 0:
        return "ACCEPTED"
    if "Traceback" in err:
        return "TRACEBACK"
    if len(lines) != 1 and not (len(lines) == 2 and lines[0].startswith("usage:")):
        return f"{len(lines)} LINES"
    return "ok"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--table", default=None, help="write the markdown table here")
    p.add_argument("--only", default=None, help="run only cases whose description contains this")
    p.add_argument("--jobs", type=int, default=3)
    p.add_argument("--timeout", type=float, default=120.0)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bad_inputs_") as d:
        files = make_files(d)
        todo = [c for c in cases(files) if args.only is None or args.only in c[0]]
        with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
            results = list(pool.map(lambda c: run_case(c[1], args.timeout), todo))
        rows, bad = [], 0
        for (what, cmd), (rc, out, err, wall) in zip(todo, results):
            v = verdict(rc, err)
            bad += v != "ok"
            lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("usage:")]
            msg = lines[-1] if lines else (out.strip().splitlines() or [""])[-1]
            hidden = set(TINY_TRAIN) | {f"out={files['out']}/ck", f"results={files['out']}/tr"}
            kept = [a for i, a in enumerate(cmd) if not (a in hidden or (a == "--set" and i + 1 < len(cmd)
                                                                          and cmd[i + 1] in hidden))]
            shown = " ".join(kept).replace(d, "$TMP") + (" (+ a tiny training config)" if cmd[0] == "train" else "")
            print(f"[{v}] {what} ({wall:.1f} s, exit {rc})\n    python -m experiments {shown}\n    -> "
                  f"{msg.replace(d, '$TMP')}", flush=True)
            if v == "TRACEBACK":
                print("    " + err.replace(d, "$TMP")[-1500:].replace("\n", "\n    "))
            cell = msg.replace(d, "$TMP").replace("|", "\\|")
            rows.append(f"| {what} | `{shown}` | {cell} | {v}, {wall:.0f} s |")
    if args.table:
        with open(args.table, "w") as fh:
            fh.write("| input tried | command (`python -m experiments ...`) | message (stderr, exit code 1 or 2) | "
                     "verdict, wall time on 2 shared cores |\n|---|---|---|---|\n")
            fh.write("\n".join(rows) + "\n")
    print(f"{len(todo) - bad} of {len(todo)} bad inputs give one clear line; {bad} do not")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
