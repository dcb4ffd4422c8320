"""`occ calibrate`: temperature scaling of a trained net (Guo et al. 2017), fit on the val split only.

The net's class probabilities become softmax(z / T) with one scalar T > 0 (z: the net's logits
per cell), T chosen to minimise the negative log-likelihood of the val split's labelled cells
(IGNORE cells excluded). T does not change any argmax, so every class-based number (mIoU, the
classes-fused maps) stays as it was; it makes the probabilities readable as probabilities, which
the probabilistic map fusion (occnet/deploy/mapping.py) needs. The NLL of softmax(z * b) is convex in
b = 1 / T, so a golden-section search over b in [0.05, 20] finds it: a few seconds on a few
million cells. No test or real frame chooses anything; the test split and any other store (the
real scene) only report ECE before / after.

Where T lives: `calibration` in the checkpoint (a plain dict of floats and strings, so it loads
by the weights-only loader of occnet.learn.checkpoint), `calibration` in the run's config.json, `calibration.json`
next to the checkpoint (with the ECE and the reliability diagram reliability.png), and in the ONNX
file (`occ export`: metadata `occ_temperature` and the division inside the graph). Each records the
sha256 digest of the weights it was fit for; a calibration whose digest differs from its
checkpoint's is refused in one line.

ECE: top-label expected calibration error, 15 equal-width confidence bins over the labelled cells:
sum_b |B_b| / N * |accuracy(B_b) - mean confidence(B_b)|.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numba as nb
import numpy as np

from labelgen.common.errors import ConfigError, StoreError, check_int
from labelgen.grid import IGNORE

N_BINS = 15
B_RANGE = (0.05, 20.0)  # inverse temperature searched


def _log_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(1, keepdims=True)
    return z - np.log(np.exp(z).sum(1, keepdims=True))


@nb.njit(cache=True)
def _nll_sum(z, labels, temperature):
    """Sum over the N rows of -log softmax(z / T)[label], in float64 (one pass: the golden-section
    search evaluates it ~60 times on up to a million cells)."""
    s = 0.0
    for i in range(z.shape[0]):
        m = -np.inf
        for c in range(z.shape[1]):
            m = max(m, np.float64(z[i, c]) / temperature)
        e = 0.0
        for c in range(z.shape[1]):
            e += math.exp(np.float64(z[i, c]) / temperature - m)
        s += math.log(e) - (np.float64(z[i, labels[i]]) / temperature - m)
    return s


def nll(logits: np.ndarray, labels: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood (nats) of labels (N,) under softmax(logits (N, C) / T)."""
    if len(labels) == 0:
        return float("nan")
    z = np.ascontiguousarray(logits)
    return float(_nll_sum(z, np.ascontiguousarray(labels, np.int64), float(temperature)) / len(labels))


def fit_temperature(logits: np.ndarray, labels: np.ndarray, iters: int = 60) -> float:
    """T minimising nll(logits, labels, T): golden-section search over b = 1 / T in B_RANGE (convex in b)."""
    if len(labels) == 0:
        raise ConfigError("calibration: no labelled cells to fit the temperature on", param="store")
    z = np.ascontiguousarray(logits)
    f = (lambda b: nll(z, labels, 1.0 / b))
    lo, hi = math.log(B_RANGE[0]), math.log(B_RANGE[1])  # search in log b: the same minimum, even steps
    g = (math.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = f(math.exp(a)), f(math.exp(b))
    for _ in range(iters):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = f(math.exp(a))
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = f(math.exp(b))
    return float(1.0 / math.exp((lo + hi) / 2))


def ece(probs: np.ndarray, labels: np.ndarray, n_bins: int = N_BINS) -> dict:
    """Top-label ECE of probs (N, C) against labels (N,), with the reliability bins
    (count, mean confidence, accuracy per bin; None where a bin is empty)."""
    p = np.asarray(probs, np.float64)
    conf, pred = p.max(1), p.argmax(1)
    hit = (pred == labels).astype(np.float64)
    b = np.minimum((conf * n_bins).astype(np.int64), n_bins - 1)
    cnt = np.bincount(b, minlength=n_bins)
    sc = np.bincount(b, conf, minlength=n_bins)
    sa = np.bincount(b, hit, minlength=n_bins)
    n = max(len(labels), 1)
    e = float(np.abs(sa - sc).sum() / n)
    return {"ece": e, "cells": int(len(labels)), "accuracy": float(hit.mean()) if len(labels) else None,
            "bins": {"count": cnt.tolist(),
                     "confidence": [float(s / c) if c else None for s, c in zip(sc, cnt)],
                     "accuracy": [float(s / c) if c else None for s, c in zip(sa, cnt)]}}


def softmax_t(logits: np.ndarray, temperature: float) -> np.ndarray:
    return np.exp(_log_softmax(np.asarray(logits, np.float64) / temperature))


def cell_logits(model, g, idx: np.ndarray, frames: int, max_cells: int, seed: int = 0, batch: int = 16,
                inputs: str = "radar"):
    """(logits (N, 3) float32, labels (N,) int64) of up to max_cells labelled cells of frames idx:
    every labelled cell of each frame, then a seeded uniform subsample if there are more. inputs: the
    net's input channels (occnet.learn.inputs), made from inputs/k{frames}."""
    import torch
    from labelgen.grid import GridSpec
    from occnet.learn.data import read_frames
    from occnet.learn.inputs import stack_inputs
    grid = GridSpec.from_dict(g.attrs["grid"])
    zs, ys = [], []
    with torch.no_grad():
        for s in range(0, len(idx), batch):
            sl = idx[s:s + batch]
            x = torch.from_numpy(stack_inputs(read_frames(g, f"inputs/k{frames}", sl), inputs, grid)).float()
            y = read_frames(g, "labels", sl)
            z = model(x).numpy()  # (B, 3, H, W)
            keep = y != IGNORE
            zs.append(np.moveaxis(z, 1, -1)[keep].astype(np.float32))
            ys.append(y[keep].astype(np.int64))
    z, y = (np.concatenate(zs), np.concatenate(ys)) if zs else (np.zeros((0, 3), np.float32), np.zeros(0, np.int64))
    if len(y) > max_cells:
        pick = np.sort(np.random.default_rng(seed).choice(len(y), max_cells, replace=False))
        z, y = z[pick], y[pick]
    return z, y


def _check_frames_args(split: str, max_frames: int) -> None:
    from labelgen.store import SPLITS
    if split not in SPLITS + ("all",):
        raise ConfigError(f"split {split!r}: expected one of {', '.join(SPLITS)}, or all", param="split", value=split)
    check_int("max_frames", max_frames)


def _frames_of(g, split: str, max_frames: int) -> np.ndarray:
    from occnet.learn.data import split_indices
    _check_frames_args(split, max_frames)
    idx = split_indices(g, split) if split != "all" else np.arange(g["labels"].shape[0])
    if len(idx) > max_frames:  # evenly spread over the split (all its scenes and radars), not the first ones
        idx = idx[np.unique(np.linspace(0, len(idx) - 1, max_frames).round().astype(np.int64))]
    return idx


def _open_for(store, cfg, path):
    from labelgen.grid import GridSpec
    from labelgen.store import open_store
    g = open_store(store)
    a = g.attrs.asdict()
    if GridSpec.from_dict(a["grid"]) != GridSpec.from_dict(cfg["grid"]):
        raise ConfigError(f"store {store}: grid {a['grid']} differs from {path}'s {cfg['grid']}", param="store",
                          value=str(store))
    if int(cfg["frames"]) not in a.get("frames", []):
        raise ConfigError(f"store {store}: no inputs/k{cfg['frames']} for {path}'s K={cfg['frames']} (the store has "
                          f"K in {a.get('frames')})", param="store", value=str(store))
    return g


def ece_before_after(model, g, frames: int, temperature: float, split: str, max_frames: int, max_cells: int,
                     inputs: str = "radar") -> dict:
    idx = _frames_of(g, split, max_frames)
    z, y = cell_logits(model, g, idx, frames, max_cells, inputs=inputs)
    return {"split": split, "frames": int(len(idx)), "before": ece(softmax_t(z, 1.0), y),
            "after": ece(softmax_t(z, temperature), y)}


def calibrate(checkpoint, store=None, max_frames: int = 128, max_cells: int = 1_000_000, threads: int | None = None,
              overwrite: bool = False) -> dict:
    """Fit T on the val split of the checkpoint's training store (or `store`), write it into the
    checkpoint, config.json and calibration.json (with ECE before / after on the test split and
    reliability.png) next to it. A checkpoint that carries a temperature is fit again only with
    `overwrite`. Returns calibration.json's content."""
    import torch
    from labelgen.common.atomic import write_json, write_text
    from occnet.learn.checkpoint import load_checkpoint, save_checkpoint, state_digest
    from occnet.learn.inputs import net_inputs
    from occnet.learn.model import UNet
    if threads:
        torch.set_num_threads(int(threads))
    _check_frames_args("val", max_frames)
    path = Path(checkpoint)
    ck = load_checkpoint(path, "train one with occ train")
    cfg = ck.get("config") or {}
    if ck.get("calibration") and not overwrite:
        old = ck["calibration"]
        raise ConfigError(f"{path}: already calibrated (T = {old.get('temperature', float('nan')):.4f}, fit on "
                          f"{old.get('fit_split', 'val')} of {old.get('store')}); pass --overwrite to fit it again",
                          param="overwrite", value=False)
    store = Path(store) if store else (Path(cfg["store"]) if cfg.get("store") else None)
    if store is None or not store.exists():
        raise ConfigError(f"store {store}: the training store to fit the temperature on does not exist (pass --store)",
                          param="store", value=str(store))
    inputs = net_inputs(cfg, path)
    g = _open_for(store, cfg, path)
    model = UNet(**cfg["model"]).eval()
    model.load_state_dict(ck["model"])
    k = int(cfg["frames"])
    val = _frames_of(g, "val", max_frames)
    if val.size == 0:
        raise ConfigError(f"store {store}: no val frames; the temperature is fit on the val split only",
                          param="store", value=str(store))
    z, y = cell_logits(model, g, val, k, max_cells, inputs=inputs)
    t = fit_temperature(z, y)
    digest = ck.get("digest") or state_digest(ck["model"])
    rec = {"temperature": t, "fit_split": "val", "store": str(store), "val_frames": int(len(val)),
           "val_cells": int(len(y)), "nll_before": nll(z, y, 1.0), "nll_after": nll(z, y, t),
           "method": "temperature scaling: softmax(logits / T), T minimising the val split's NLL",
           "checkpoint_digest": digest}
    report = {"checkpoint": str(path), "calibration": rec,
              "ece": {"val": {"split": "val", "frames": int(len(val)), "before": ece(softmax_t(z, 1.0), y),
                              "after": ece(softmax_t(z, t), y)}}}
    from occnet.learn.data import split_indices
    if split_indices(g, "test").size:
        report["ece"]["test"] = ece_before_after(model, g, k, t, "test", max_frames, max_cells, inputs)
    save_checkpoint({**ck, "calibration": rec}, path)
    cj = path.parent / "config.json"
    if cj.exists():
        c = json.loads(cj.read_text())
        c["calibration"] = {**rec, "checkpoint": path.name}
        write_text(cj, json.dumps(c, indent=2) + "\n")
    out = path.parent / "calibration.json"
    write_json(out, report, indent=1)
    reliability_png({n: e for n, e in report["ece"].items() if n == "test"} or report["ece"],
                    path.parent / "reliability.png", f"{path.parent.name}: T = {t:.3f} (fit on val)")
    return report


def evaluate_calibration(checkpoint, store, out, split: str = "test", max_frames: int = 128,
                         max_cells: int = 1_000_000, label: str | None = None, overwrite: bool = False) -> dict:
    """ECE before / after the checkpoint's stored temperature on a store's split (information only:
    nothing is chosen), written to out.json and out.png; an existing out.json is replaced only with
    `overwrite`."""
    from labelgen.common.atomic import refuse_existing, write_json
    from occnet.learn.checkpoint import check_calibration, load_checkpoint, state_digest
    from occnet.learn.inputs import net_inputs
    from occnet.learn.model import UNet
    _check_frames_args(split, max_frames)
    path = Path(checkpoint)
    refuse_existing(Path(out).with_suffix(".json"), overwrite)
    ck = load_checkpoint(path, "train one with occ train")
    cfg = ck.get("config") or {}
    if "calibration" not in ck:
        raise StoreError(f"{path}: checkpoint carries no calibration; run `occ calibrate --checkpoint {path}` first")
    t = check_calibration(ck["calibration"], ck.get("digest") or state_digest(ck["model"]), path)
    inputs = net_inputs(cfg, path)
    g = _open_for(store, cfg, path)
    model = UNet(**cfg["model"]).eval()
    model.load_state_dict(ck["model"])
    r = ece_before_after(model, g, int(cfg["frames"]), t, split, max_frames, max_cells, inputs)
    if r["frames"] == 0:
        raise ConfigError(f"store {store}: no {split} frames", param="split", value=split)
    name = label or f"{Path(store).name} {split}"
    rep = {"checkpoint": str(path), "store": str(store), "temperature": t, "ece": {name: r},
           "note": "information only: the temperature was fit on the synthetic val split"}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out.with_suffix(".json"), rep, indent=1)
    reliability_png({name: r}, out.with_suffix(".png"), f"{path.parent.name}: T = {t:.3f} (fit on synthetic val)")
    return rep


def reliability_png(results: dict, path: Path, title: str) -> Path:
    """Reliability diagrams (accuracy against confidence per bin, before and after T), one panel per entry."""
    import io
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from labelgen.common.atomic import write_bytes
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items()):
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--")
        for key, col in (("before", "tab:red"), ("after", "tab:blue")):
            b = r[key]["bins"]
            pts = [(c, a) for c, a in zip(b["confidence"], b["accuracy"]) if c is not None]
            if pts:
                ax.plot(*zip(*pts), marker="o", color=col, label=f"{'T = 1' if key == 'before' else 'calibrated'}: "
                                                                 f"ECE {r[key]['ece']:.3f}")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence (top class)", ylabel="accuracy",
               title=f"{name} ({r['frames']} frames)")
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return Path(path)


def report_section(results_dir) -> list[str]:
    """REPORT.md lines: ECE before / after temperature scaling from results_dir/calibration/*.json
    (`occ calibrate --store STORE --split SPLIT`), with their reliability diagrams."""
    results_dir = Path(results_dir)
    files = sorted((results_dir / "calibration").glob("*.json"))
    L = ["## Calibration (temperature scaling)", ""]
    if not files:
        return L + ["Not run (no `calibration/*.json`; run `occ calibrate --store STORE --split test --out "
                    f"{results_dir}/calibration/NAME`).", ""]
    L += ["Temperature T fit on the synthetic val split only (`occ calibrate`: softmax(logits / T), T minimising "
          "the val NLL); top-label ECE over the labelled cells (15 bins) before (T = 1) and after. Other splits "
          "and the real scene are information only: nothing is chosen on them.", "",
          "| net | evaluated on | frames | T | ECE before | ECE after |", "|---|---|---|---|---|---|"]
    pngs = []
    for f in files:
        r = json.loads(f.read_text())
        for name, e in r["ece"].items():
            L.append(f"| {Path(r['checkpoint']).parent.name} ({r['checkpoint']}) | {name} | {e['frames']} | "
                     f"{r['temperature']:.3f} | {e['before']['ece']:.4f} | {e['after']['ece']:.4f} |")
        if f.with_suffix(".png").exists():
            pngs.append(f.with_suffix(".png").relative_to(results_dir))
    L += [""] + [f"![reliability diagram {p.stem}]({p})" for p in pngs] + [""]
    return L
