"""Every plot of the results, drawn from result files (occnet.eval.evaluate) and the store alone:
the frames curve, the qualitative panels, the training curves. PNGs are written atomically.

Grid images are drawn with x (range, forward) up and y (left) to the left, as seen from above.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from labelgen.common.atomic import atomic_file
from labelgen.grid import IGNORE, LABEL_COLORS
from occnet.learn.store_frames import decode_codes, open_store, read_frames


def save(fig, path, dpi: int) -> Path:
    """fig as a PNG at path, written atomically; the figure is closed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    plt.close(fig)
    return path


def label_image(codes: np.ndarray) -> np.ndarray:
    """Class codes (rows, cols) -> gray image in the paper's colours (labelgen.grid.LABEL_COLORS), x up, y left."""
    img = np.full(codes.shape, np.nan)
    for c, v in LABEL_COLORS.items():
        img[codes == c] = v
    return img[::-1, ::-1]


def input_image(inp: np.ndarray) -> np.ndarray:
    """Binary radar grid -> white returns on black, x up, y left."""
    return (inp > 0).astype(float)[::-1, ::-1]


def plot_frames_curve(sweep: dict, path: Path) -> Path:
    """Frames figure: mIoU vs K (net blue, ray trace red, best classic ISM green line), absolute and
    relative to the reference method at the smallest K (the net if it has that K, else ray trace)."""
    ks = sweep["ks"]
    ref = sweep["reference"]["miou"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, rel in zip(axes, (False, True)):
        f = (lambda v: 100.0 * (v / ref - 1.0)) if rel else (lambda v: v)
        for key, colour, lab in (("net", "tab:blue", "Occupancy net"), ("raytrace", "tab:red", "Ray trace")):
            pts = sorted((int(k), v) for k, v in sweep[key].items() if v is not None)
            if pts:
                ax.plot([k for k, _ in pts], [f(v) for _, v in pts], "o-", color=colour, label=lab)
        ism = sweep.get("ism")
        if ism and ism.get("miou") is not None:
            ax.axhline(f(ism["miou"]), color="tab:green", label=f"best classic ISM ({ism['method']}, K={ism['K']})")
        ax.set_xscale("log")
        ax.set_xticks(ks)
        ax.set_xticklabels([str(k) for k in ks])
        ax.set_xlabel("aggregated radar sweeps K")
        ax.set_ylabel(f"mIoU change vs {sweep['reference']['method']} at K={sweep['reference']['k']} (%)" if rel
                      else "test mIoU")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return save(fig, path, 110)


def _panel_rows(store, ism: dict, net: dict | None):
    """(chosen [(frame, channel)], K, image rows, net note) of the panels, or (None, note)."""
    k, rec = int(ism["K"]), ism["panels"]
    chosen = [(int(f), c) for f, c in zip(rec["frames"], rec["channels"])]
    if not chosen:
        return None, "no test frames for panels"
    g, _, _ = open_store(store, k)
    idx = np.array([f for f, _ in chosen])
    order = np.argsort(idx)
    inv = np.argsort(order)  # store order back to the chosen (channel) order
    lab = read_frames(g, "labels", idx[order])[inv]
    inp = read_frames(g, f"inputs/k{k}", idx[order])[inv]
    ism_pred = decode_codes(rec["pred"])
    net_pred, net_note = None, "no net result with this K"
    if net is not None and int(net["K"]) == k and net.get("panels", {}).get("frames") == rec["frames"]:
        net_pred, net_note = decode_codes(net["panels"]["pred"]), f"net {net['checkpoint']['path']}"
    masked = (lambda pred: [label_image(np.where(y == IGNORE, IGNORE, x)) for x, y in zip(pred, lab)])
    rows = [("ground truth", [label_image(x) for x in lab]), (f"radar input K={k}", [input_image(x) for x in inp]),
            (f"classic ISM ({ism['method']})", masked(ism_pred)),
            ("occupancy net", masked(net_pred) if net_pred is not None else None)]
    return (chosen, k, rows), net_note


def plot_panels(store, results: dict, path: Path) -> tuple[Path | None, str]:
    """Qualitative figure: rows ground truth | radar input | classic ISM | occupancy net (masked
    with the ground truth's ignore), columns the test frames the evaluation chose and predicted
    (results[...]['panels']). Returns (path or None, note)."""
    isms = [results[n] for n in ("delta", "gaussian") if n in results]
    if not isms:
        return None, "no classic ISM result, so no qualitative panels"
    ism = max(isms, key=lambda r: r["search"]["val"]["miou"] or -1)  # chosen on val, not test
    if "panels" not in ism:
        return None, f"{ism['name']}.json has no panel predictions (written before they were recorded; evaluate again)"
    drawn, note = _panel_rows(store, ism, results.get("net"))
    if drawn is None:
        return None, note
    chosen, k, rows = drawn
    n = len(chosen)
    fig, axes = plt.subplots(4, n, figsize=(1.5 * n + 0.8, 4 * 3.2), squeeze=False)
    for r, (title, imgs) in enumerate(rows):
        for c in range(n):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if imgs is None:
                ax.set_facecolor("white")
                ax.text(0.5, 0.5, "no net\nresult", ha="center", va="center", transform=ax.transAxes, fontsize=8)
            else:
                ax.imshow(imgs[c], cmap="gray", vmin=0, vmax=1, interpolation="nearest", aspect="auto")
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
            if r == 0:
                ax.set_title(f"{chosen[c][1].replace('RADAR_', '')}\nframe {chosen[c][0]}", fontsize=7)
    fig.tight_layout()
    return save(fig, path, 100), f"frames {[f for f, _ in chosen]} (K={k}); ISM: {ism['method']} (best val mIoU); {note}"


def plot_training(runs_dir: Path, path: Path) -> tuple[Path | None, list[str]]:
    """Val mIoU and train loss per epoch of every metrics.jsonl under runs_dir (one line per run)."""
    # natural order: k1, k5, k10, k20 (not k1, k10, k20, k5)
    files = sorted(Path(runs_dir).rglob("metrics.jsonl"),
                   key=lambda f: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(f.parent))])
    runs = []
    for f in files:
        lines = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
        if lines:
            runs.append((str(f.parent.relative_to(runs_dir)) if f.parent != Path(runs_dir) else f.parent.name, lines))
    if not runs:
        return None, []
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, lines in runs:
        ep = [m["epoch"] for m in lines]
        a1.plot(ep, [m.get("val_miou") for m in lines], "o-", ms=3, label=name)
        a2.plot(ep, [m.get("train_loss") for m in lines], "o-", ms=3, label=name)
    a1.set(xlabel="epoch", ylabel="val mIoU")
    a2.set(xlabel="epoch", ylabel="train loss")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    fig.tight_layout()
    save(fig, path, 110)
    return path, [f"{n}: {len(log)} epochs, best val mIoU {max((m.get('val_miou') or 0) for m in log):.4f}" for n, log in runs]
