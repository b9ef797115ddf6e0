"""The VFM suitability analysis of `sec:interprebility`, for the default encoder and the ViT.

    python -m experiments.vfm_analysis                 # writes results/vfm_analysis/
    python -m experiments.vfm_analysis --quick         # fewer sequence frames, no candidate ablations

1. Separation (`fig:projections_svc`): 3 terrains x 5 images (480 x 640, seeds 0-4), one-vs-rest
   linear SVMs (squared hinge, C = 1) on z-scored patch features; histograms of each patch's
   score w_k . z + b_k per class, margins at -1 and +1; held-out accuracy (fit on seeds 0-2, test on
   3-4); night accuracy of the day-fitted classifier and the night shift measure; where the
   adversarial terrains land.
2. Continuity (`fig:sequencial_images_dino`): 45 frames sliding across a sand-to-grass crossing;
   an SVM fitted on the patches of the first (sand) and last (grass) frame; histograms of all
   patches of 8 frames and the score of the central patch along all 45 frames.
3. Default-encoder candidates: the same measures for ablations of the default encoder and the
   random-weight ViT-S/16, the evidence behind the choice of the default.

The ViT is DINO ViT-S/16 when its weights are on disk (`magic_jax.vision.dino_weights`), else the
same architecture with random weights, labelled as such: not DINO.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.harness import save_figure  # noqa: E402

from magic_jax.vision import terrain_images as ti  # noqa: E402
from magic_jax.vision.default_encoder import TextureEncoder  # noqa: E402
from magic_jax.vision.dino_weights import find_dino_weights  # noqa: E402
from magic_jax.vision.encoders import make_encoder  # noqa: E402
from magic_jax.vision.linear_probe import fit_ovr_svm  # noqa: E402

OUT_DIR = Path("results") / "vfm_analysis"
N_IMAGES = 5
TRAIN_SEEDS = 3
C_SVM = 1.0


def encode(encoder, images: np.ndarray, chunk: int = 5) -> np.ndarray:
    """(n, h, w, 3) float images -> (n, h // xi, w // xi, xi_f) features, `chunk` images per call."""
    return np.concatenate([np.asarray(encoder(images[i:i + chunk])) for i in range(0, len(images), chunk)])


def flat(f: np.ndarray) -> np.ndarray:
    return f.reshape(-1, f.shape[-1])


def night_shift_ratio(day: dict, night: dict) -> float:
    """Mean |z(night patch) - z(same day patch)| over patches / mean distance between terrain centroids.

    z-scoring uses the day features of all terrains, so the measure has no units and compares
    encoders; below 1 means night moves a patch less than a change of terrain does."""
    x = np.concatenate([flat(day[n]) for n in ti.TERRAIN_NAMES])
    mean, std = x.mean(0), x.std(0) + 1e-8
    z = {n: (flat(day[n]) - mean) / std for n in ti.TERRAIN_NAMES}
    zn = {n: (flat(night[n]) - mean) / std for n in ti.TERRAIN_NAMES}
    cents = [z[n].mean(0) for n in ti.TERRAIN_NAMES]
    between = np.mean([np.linalg.norm(cents[a] - cents[b]) for a in range(3) for b in range(a + 1, 3)])
    shift = np.mean([np.linalg.norm(zn[n] - z[n], axis=1).mean() for n in ti.TERRAIN_NAMES])
    return float(shift / between)


def margin_stats(scores: np.ndarray, positive: np.ndarray) -> dict:
    """Separation of one OVR problem, in score units (the SVM margin spans -1 .. +1)."""
    pos, neg = scores[positive], scores[~positive]
    return {
        "gap": float(pos.min() - neg.max()),  # > 0: linearly separated; >= 2: nobody inside the margin
        "p1_pos": float(np.percentile(pos, 1)), "p99_neg": float(np.percentile(neg, 99)),
        "inside_margin": float(np.mean(np.abs(scores) < 1.0)),
        "separation_index": float((pos.mean() - neg.mean()) / (pos.std() + neg.std())),
        "mean_pos": float(pos.mean()), "mean_neg": float(neg.mean()),
    }


def separation_analysis(encoder, day: dict, night: dict, adversarial: dict) -> dict:
    """Part 1 for one encoder: OVR-SVC margins, held-out and night accuracy, adversarial assignment."""
    names = ti.TERRAIN_NAMES
    x_all = np.concatenate([flat(day[n]) for n in names])
    per_image = day[names[0]].shape[1] * day[names[0]].shape[2]
    y_all = np.repeat(np.arange(3), N_IMAGES * per_image)
    probe = fit_ovr_svm(x_all, y_all, 3, C_SVM)
    scores = probe.scores(x_all)
    held = fit_ovr_svm(np.concatenate([flat(day[n][:TRAIN_SEEDS]) for n in names]),
                       np.repeat(np.arange(3), TRAIN_SEEDS * per_image), 3, C_SVM)
    x_te = np.concatenate([flat(day[n][TRAIN_SEEDS:]) for n in names])
    y_te = np.repeat(np.arange(3), (N_IMAGES - TRAIN_SEEDS) * per_image)
    x_night = np.concatenate([flat(night[n]) for n in names])
    z_day = (x_all - probe.mean) / probe.std
    cents = np.stack([z_day[y_all == k].mean(0) for k in range(3)])
    within = np.mean([np.linalg.norm(z_day[y_all == k] - cents[k], axis=1).mean() for k in range(3)])
    adv = {}
    for name, f in adversarial.items():
        z = (flat(f) - probe.mean) / probe.std
        d = np.linalg.norm(z[:, None, :] - cents[None], axis=-1)
        adv[name] = {
            "assigned": {names[k]: float(np.mean(probe.predict(flat(f)) == k)) for k in range(3)},
            "distance_to_nearest_centroid_over_within_spread": float(d.min(axis=1).mean() / within),
        }
    return {
        "feature_dim": int(encoder.feature_dim), "patch_size": int(encoder.patch_size),
        "train_accuracy": probe.accuracy(x_all, y_all),
        "heldout_accuracy": held.accuracy(x_te, y_te),
        "night_accuracy": probe.accuracy(x_night, y_all),
        "night_shift_ratio": night_shift_ratio(day, night),
        "margin_width_z": probe.margin_width().tolist(),
        "per_class": {names[k]: margin_stats(scores[:, k], y_all == k) for k in range(3)},
        "adversarial": adv,
        "_scores": scores, "_labels": y_all,
    }


def sequence_analysis(encoder, frames: np.ndarray, masks: np.ndarray, shown: list[int]) -> dict:
    """Part 2 for one encoder: SVM on the first and last frame, central-patch score along the frames.

    The masks give the true share of the second terrain under every patch, so the continuity
    measure is how well the central patch's score follows that share (Pearson r), beside the
    largest frame-to-frame jump relative to the score's first-to-last span."""
    f = encode(encoder, frames)
    n, h0, w0, d = f.shape
    xi = encoder.patch_size
    x = np.concatenate([flat(f[:1]), flat(f[-1:])])
    probe = fit_ovr_svm(x, np.repeat([0, 1], h0 * w0), 2, C_SVM)
    score = lambda a: probe.scores(a)[:, 1]  # noqa: E731  (second terrain positive)
    r0, c0 = h0 // 2, w0 // 2
    central = np.array([score(f[i, r0, c0][None])[0] for i in range(n)])
    share = masks[:, r0 * xi:(r0 + 1) * xi, c0 * xi:(c0 + 1) * xi].mean(axis=(1, 2))
    patch_share = masks[:, :h0 * xi, :w0 * xi].reshape(n, h0, xi, w0, xi).mean(axis=(2, 4)).reshape(-1)
    all_scores = np.concatenate([score(flat(f[i])) for i in range(n)])
    steps = np.abs(np.diff(central))
    span = abs(central[-1] - central[0])
    return {
        "central_patch": [r0, c0], "central_score": central.tolist(), "central_share": share.tolist(),
        "central_r": float(np.corrcoef(central, share)[0, 1]),
        "all_patches_r": float(np.corrcoef(all_scores, patch_share)[0, 1]),
        "max_step_over_span": float(steps.max() / span), "median_step_over_span": float(np.median(steps) / span),
        "_shown_scores": {i: score(flat(f[i])) for i in shown},
    }


def plot_projections(results: dict, path: Path) -> None:
    names = ti.TERRAIN_NAMES
    encs = list(results)
    fig, axes = plt.subplots(3, len(encs), figsize=(5 * len(encs), 7), squeeze=False)
    for j, e in enumerate(encs):
        s, y = results[e]["_scores"], results[e]["_labels"]
        for k in range(3):
            ax = axes[k, j]
            lo, hi = np.percentile(s[:, k], [0.5, 99.5])
            bins = np.linspace(min(lo, -3), max(hi, 3), 120)
            ax.hist(s[y == k, k], bins=bins, alpha=0.7, label=names[k], color="tab:green")
            ax.hist(s[y != k, k], bins=bins, alpha=0.7, label="rest", color="tab:gray")
            for v in (-1, 1):
                ax.axvline(v, color="k", ls="--", lw=0.8)
            ax.set_title(f"{e}: {names[k]} vs rest", fontsize=9)
            ax.legend(fontsize=7)
            ax.set_yscale("log")
    axes[-1, 0].set_xlabel("score w.z + b (margin at -1, +1)")
    fig.tight_layout()
    save_figure(fig, str(path), dpi=110)   # atomic: temporary file, then rename


def plot_sequence(frames: np.ndarray, results: dict, shown: list[int], path: Path) -> None:
    encs = list(results)
    fig = plt.figure(figsize=(16, 3 + 2.5 * len(encs) * 2))
    gs = fig.add_gridspec(1 + 2 * len(encs), len(shown))
    for c, i in enumerate(shown):
        ax = fig.add_subplot(gs[0, c])
        ax.imshow(frames[i])
        ax.set_title(f"frame {i}", fontsize=8)
        ax.axis("off")
    for r, e in enumerate(encs):
        for c, i in enumerate(shown):
            ax = fig.add_subplot(gs[1 + 2 * r, c])
            ax.hist(results[e]["_shown_scores"][i], bins=40, color="tab:blue")
            ax.axvline(0, color="k", lw=0.8)
            ax.tick_params(labelsize=6)
            if c == 0:
                ax.set_ylabel(e, fontsize=8)
        ax = fig.add_subplot(gs[2 + 2 * r, :])
        ax.plot(results[e]["central_score"], "o-", ms=3, label="central patch score")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_ylabel("score", fontsize=8)
        twin = ax.twinx()
        twin.plot(results[e]["central_share"], color="tab:green", alpha=0.6, label="true grass share of the patch")
        twin.set_ylim(-0.05, 1.05)
        twin.set_ylabel("grass share", fontsize=8)
        ax.legend(loc="upper left", fontsize=7)
        twin.legend(loc="lower right", fontsize=7)
        ax.set_title(f"{e}: central patch along the {len(frames)} frames (sand -> grass)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, str(path), dpi=100)   # atomic: temporary file, then rename


def plot_terrains(day: dict, night: dict, adversarial: dict, path: Path) -> None:
    tiles = [(n, day[n][0]) for n in ti.TERRAIN_NAMES] + [(n + " night", night[n][0]) for n in ti.TERRAIN_NAMES]
    tiles += [(n, adversarial[n][0]) for n in adversarial]
    fig, axes = plt.subplots(1, len(tiles), figsize=(2.6 * len(tiles), 2.4))
    for ax, (t, im) in zip(axes, tiles):
        ax.imshow(im)
        ax.set_title(t, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, str(path), dpi=100)   # atomic: temporary file, then rename


def _public(d):
    if isinstance(d, dict):
        return {k: _public(v) for k, v in d.items() if not str(k).startswith("_")}
    return d


def _write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def report(summary: dict) -> str:
    sep, seq, cand = summary["separation"], summary["sequence"], summary.get("candidates", {})
    lines = ["# VFM analysis (`sec:interprebility`)", "",
             f"Encoders: {', '.join(sep)}. {summary['vit_note']}", "",
             "## Separation of sand / grass / ice (`fig:projections_svc`)", "",
             f"3 terrains x {N_IMAGES} procedural 480 x 640 images, one-vs-rest squared-hinge linear SVMs (C = {C_SVM}) "
             "on z-scored patch features. Scores are w.z + b, so the SVM margin spans -1 .. +1. "
             "gap = lowest score of the class minus highest score of the rest (> 0: separated, >= 2: "
             "no patch inside the margin); separation index = (mean_pos - mean_neg) / (std_pos + std_neg), "
             "i.e. the distance between the histograms in units of their widths.", "",
             "| encoder | class | gap | inside margin | separation index | margin width 2/|w| (z units) |",
             "| --- | --- | ---: | ---: | ---: | ---: |"]
    for e, r in sep.items():
        for k, (n, m) in enumerate(r["per_class"].items()):
            lines.append(f"| {e} | {n} | {m['gap']:.2f} | {m['inside_margin']:.3f} | {m['separation_index']:.2f} "
                         f"| {r['margin_width_z'][k]:.3f} |")
    lines += ["", "| encoder | xi_f | train acc | held-out acc (fit seeds 0-2, test 3-4) | night acc (day fit) "
              "| night shift ratio | sand_lookalike -> | ice_changed -> |", "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- |"]
    for e, r in sep.items():
        adv = {n: max(a["assigned"], key=a["assigned"].get) + f" {max(a['assigned'].values()):.2f} "
               f"(OOD {a['distance_to_nearest_centroid_over_within_spread']:.1f})" for n, a in r["adversarial"].items()}
        lines.append(f"| {e} | {r['feature_dim']} | {r['train_accuracy']:.4f} | {r['heldout_accuracy']:.4f} | "
                     f"{r['night_accuracy']:.4f} | {r['night_shift_ratio']:.3f} | {adv.get('sand_lookalike', '')} | "
                     f"{adv.get('ice_changed', '')} |")
    lines += ["", "Night shift ratio: mean distance between a night patch and the same day patch over the mean "
              "distance between terrain centroids (z-scored day features; < 1: night moves a patch less "
              "than a change of terrain). OOD: mean distance of the adversarial patches to the nearest "
              "terrain centroid over the mean within-terrain distance (about 1 = looks like that terrain).", "",
              "## Continuity along a sand -> grass crossing (`fig:sequencial_images_dino`)", "",
              f"{summary['config']['sequence_frames']} frames, camera moving {summary['config']['sequence_step']} px per "
              "frame over a band where grass islands grow from 0 % to 100 %; SVM fitted on the first (sand) and "
              "last (grass) frame. r = Pearson correlation between a patch's score and its true grass share "
              "(from the generator's mask), for the central patch along the frames and for all patches of all frames.", "",
              "| encoder | first score | last score | r central patch | r all patches | max step / span | median step / span |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for e, r in seq.items():
        c = r["central_score"]
        lines.append(f"| {e} | {c[0]:.2f} | {c[-1]:.2f} | {r['central_r']:.3f} | {r['all_patches_r']:.3f} | "
                     f"{r['max_step_over_span']:.3f} | {r['median_step_over_span']:.3f} |")
    if cand:
        lines += ["", "## Default-encoder candidates (the evidence for the default)", "",
                  f"| candidate | xi_f | held-out acc | night acc | night shift ratio | sand gap | ms / image ({summary['device']}, batches of 5, this run) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for e, r in cand.items():
            lines.append(f"| {e} | {r['feature_dim']} | {r['heldout_accuracy']:.4f} | {r['night_accuracy']:.4f} | "
                         f"{r['night_shift_ratio']:.3f} | {r['per_class']['sand']['gap']:.2f} | {r['ms_per_image']:.1f} |")
    lines += ["", "Figures: `projections_svc.png`, `sequence.png`, `terrains.png`.", "",
              "Paper: DINO separates grass, sand and snow photographs with margins much wider than the "
              "histograms and varies continuously from flagstones to gravel. Here the images are procedural "
              "and far easier than photographs, so high accuracies are expected of any encoder; the night "
              "and continuity measures are the informative ones.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    from experiments.cli import tool_args

    args = tool_args(argv, __doc__, OUT_DIR, "quick", "12 sequence frames, no candidate ablations")
    t_start = time.time()

    day_img = {n: np.stack([ti.terrain_image(n, s) for s in range(N_IMAGES)]) for n in ti.TERRAIN_NAMES}
    night_img = {n: np.stack([ti.terrain_image(n, s, night=True) for s in range(N_IMAGES)]) for n in ti.TERRAIN_NAMES}
    adv_img = {n: np.stack([ti.terrain_image(n, s) for s in range(N_IMAGES)]) for n in ti.ADVERSARIAL_NAMES}
    n_frames, step = (12, 128) if args.quick else (45, 32)
    frames_u8, masks = ti.crossing_sequence("sand", "grass", n_images=n_frames, step=step)
    frames = frames_u8.astype(np.float32) / 255.0
    shown = [int(round(i)) for i in np.linspace(0, n_frames - 1, 8)]

    vit_name = "dino_vits16" if find_dino_weights("vit_small_patch16") is not None else "random_vits16"
    vit_note = ("ViT-S/16 with DINO weights." if vit_name == "dino_vits16" else
                "No DINO weights on disk: 'random_vits16' is ViT-S/16 with random weights, NOT DINO "
                "(put dino_deitsmall16_pretrain.pth in checkpoints/dino/ and rerun for the paper's encoder).")
    encoders = {"texture": make_encoder("texture"), vit_name: make_encoder(vit_name)}

    sep, seq, cand, timing = {}, {}, {}, {}
    for name, enc in encoders.items():
        encode(enc, day_img["sand"])  # compile before timing
        t = time.time()
        day = {n: encode(enc, day_img[n]) for n in ti.TERRAIN_NAMES}
        timing[name] = (time.time() - t) / (3 * N_IMAGES) * 1e3
        night = {n: encode(enc, night_img[n]) for n in ti.TERRAIN_NAMES}
        adv = {n: encode(enc, adv_img[n]) for n in ti.ADVERSARIAL_NAMES}
        sep[name] = separation_analysis(enc, day, night, adv)
        seq[name] = sequence_analysis(enc, frames, masks, shown)
        print(f"{name}: held-out {sep[name]['heldout_accuracy']:.4f}, night {sep[name]['night_accuracy']:.4f}, "
              f"shift {sep[name]['night_shift_ratio']:.3f}", flush=True)

    if not args.quick:
        ablations = {"texture (default)": None, "texture, linear intensities": TextureEncoder(log_domain=False),
                     "texture, no 3x3 context": TextureEncoder(context=False)}
        for label, enc in ablations.items():
            if enc is None:
                cand[label] = {**sep["texture"], "ms_per_image": timing["texture"]}
                continue
            encode(enc, day_img["sand"])
            t = time.time()
            day = {n: encode(enc, day_img[n]) for n in ti.TERRAIN_NAMES}
            ms = (time.time() - t) / (3 * N_IMAGES) * 1e3
            night = {n: encode(enc, night_img[n]) for n in ti.TERRAIN_NAMES}
            cand[label] = {**separation_analysis(enc, day, night, {}), "ms_per_image": ms}
        cand[f"{vit_name} (ViT-S/16)"] = {**sep[vit_name], "ms_per_image": timing[vit_name]}

    plot_projections(sep, args.out / "projections_svc.png")
    plot_sequence(frames_u8, seq, shown, args.out / "sequence.png")
    plot_terrains({n: day_img[n] for n in day_img}, night_img, adv_img, args.out / "terrains.png")
    summary = {
        "experiment": "vfm_analysis",
        "config": {"n_images_per_class": N_IMAGES, "train_seeds_for_heldout": list(range(TRAIN_SEEDS)),
                   "image_shape": list(ti.IMAGE_SHAPE), "svm": f"squared hinge, C={C_SVM}, z-scored, OVR",
                   "night_brightness": ti.NIGHT_BRIGHTNESS, "sequence_frames": n_frames, "sequence_step": step,
                   "sequence": "sand -> grass", "seeds": list(range(N_IMAGES))},
        "vit_note": vit_note, "separation": _public(sep), "sequence": _public(seq), "candidates": _public(cand),
        "versions": {"jax": jax.__version__, "numpy": np.__version__}, "device": jax.devices()[0].device_kind,
        "runtime_s": round(time.time() - t_start, 1),
    }
    _write(args.out / "summary.json", json.dumps(summary, indent=1))
    _write(args.out / "report.md", report(summary))
    print(f"wrote {args.out}/report.md, summary.json and figures in {summary['runtime_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
