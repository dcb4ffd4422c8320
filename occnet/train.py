"""Training the occupancy net as in the paper: SGD(0.05, momentum 0.9), Lovász-softmax loss,
lr x0.9 when val mIoU plateaus, horizontal-flip augmentation, val mIoU every epoch.

out/ holds config.json, metrics.jsonl (one JSON line per epoch), last.pt (every epoch) and
best.pt (best val mIoU), all written atomically. `resume=True` continues from last.pt and ends
where an uninterrupted run would (same weights and metrics on CPU). On CPU a run is
deterministic for a (seed, workers) pair; another worker count batches frames differently.

ddp=True (under torchrun): DistributedDataParallel over WORLD_SIZE processes. batch_size stays
the global batch (each rank takes batch_size / W frames of the same shuffled stream, see
occnet.data), BatchNorm uses global-batch statistics (occnet.distributed), the val confusion
matrix and the train loss are summed over ranks, and rank 0 alone prints and writes out/. With a
loss that is a per-frame mean (ce; wce when every frame has the same number of valid cells) the
run follows the single-process run of the same flags up to float rounding. Lovasz-softmax treats
the batch as one image; under DDP each rank's B/W frames are that image, so the objective is the
mean of the ranks' Lovasz losses, not the Lovasz loss of the global batch.
"""
from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from labelgen.grid import CLASS_NAMES, IGNORE
from labelgen.errors import DataError
from occnet import distributed as D
from occnet import metrics
from occnet.data import FrameStream, class_counts, make_loader, open_store, split_indices
from occnet.lovasz import lovasz_softmax
from occnet.model import PRESETS, UNet

LOSSES = ("lovasz", "ce", "wce", "lovasz+ce")
RUN_FILES = ("config.json", "metrics.jsonl", "last.pt", "best.pt")
MOMENTUM = 0.9
PLATEAU = {"mode": "max", "factor": 0.9, "patience": 2}  # torch semantics: decay after the 3rd flat epoch
COSINE_FLOOR = 0.02     # cosine schedule ends at lr x this
SCHEDULES = ("plateau", "cosine")


def scheduler_config(schedule: str, epochs: int, lr: float) -> dict:
    """What config.json records of the lr schedule; make_scheduler builds it from exactly this."""
    if schedule == "plateau":
        return {"type": "ReduceLROnPlateau(val_miou)", **PLATEAU}
    return {"type": "CosineAnnealingLR(per epoch)", "T_max": max(int(epochs), 1), "eta_min": float(lr) * COSINE_FLOOR}


def make_scheduler(opt, cfg: dict):
    if cfg["type"].startswith("ReduceLROnPlateau"):
        return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, **PLATEAU)
    return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg["T_max"], eta_min=cfg["eta_min"])


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DataError(f"--device {device}: CUDA is not available here (use --device cpu or auto)")
    return torch.device(device)


def class_weights(counts: np.ndarray) -> list[float]:
    """Inverse-frequency weights w_c = N / (3 n_c) (1 for balanced classes); 0 for an absent class."""
    counts = np.asarray(counts, np.float64)
    w = np.where(counts > 0, counts.sum() / (len(counts) * np.maximum(counts, 1)), 0.0)
    return [float(v) for v in w]


def _ce(logits, y, weight=None):
    """Cross entropy over non-ignored cells; 0 (with a graph) when none is valid."""
    if not (y != IGNORE).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, y, weight=weight, ignore_index=IGNORE)


def make_loss(name: str, weights: list[float] | None, device):
    """Loss name -> fn(logits (B, 3, H, W) float32, labels (B, H, W) int64) -> scalar."""
    if name not in LOSSES:
        raise DataError(f"--loss {name}: unknown loss; expected one of {', '.join(LOSSES)}")
    w = torch.tensor(weights, dtype=torch.float32, device=device) if weights else None
    return {
        "lovasz": lambda z, y: lovasz_softmax(z.softmax(1), y, ignore=IGNORE),
        "ce": lambda z, y: _ce(z, y),
        "wce": lambda z, y: _ce(z, y, w),
        "lovasz+ce": lambda z, y: lovasz_softmax(z.softmax(1), y, ignore=IGNORE) + _ce(z, y),
    }[name]


@torch.no_grad()
def evaluate(model, loader, device, amp: bool = False) -> np.ndarray:
    """(3, 3) confusion matrix (rows truth, cols prediction) over every frame the loader yields."""
    model.eval()
    cm = np.zeros((3, 3), np.int64)
    for x, y in loader:
        with torch.autocast(device.type, enabled=amp):
            z = model(x.to(device).float().unsqueeze(1))
        cm += metrics.confusion(z.argmax(1).cpu().numpy(), y.numpy())
    return cm


def save_atomic(obj, path: Path):
    """torch.save to a temporary file then os.replace, so path is always a whole checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict):
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _check_same(ck_cfg: dict, cfg: dict, path: Path):
    """Refuse to resume a checkpoint whose grid, K or model differ from this run's."""
    for key in ("grid", "frames", "in_channels", "model"):
        if ck_cfg.get(key) != cfg[key]:
            raise DataError(f"{path}: checkpoint {key} {ck_cfg.get(key)} differs from this run's {cfg[key]}; "
                            f"use another --out or --overwrite")
    old, new = ck_cfg.get("scheduler") or {}, cfg["scheduler"]
    # a cosine schedule is laid out over --epochs from --lr: resuming it with others would bend it
    if old.get("type") != new["type"] or (new["type"].startswith("Cosine") and old != new):
        raise DataError(f"{path}: checkpoint scheduler {old} differs from this run's {new}; resume with the same "
                        f"--schedule, --epochs and --lr, or use another --out or --overwrite")


def _summary_line(m: dict, epochs: int, best: bool) -> str:
    iou = "  ".join(f"{k} {v:.3f}" if v is not None else f"{k} -" for k, v in m["val_iou"].items())
    return (f"epoch {m['epoch']}/{epochs}  loss {m['train_loss']:.4f}  val mIoU {m['val_miou']:.4f} ({iou})  "
            f"lr {m['lr']:.4g}  {m['samples_per_s']:.0f} samples/s  {m['seconds']:.1f} s" + ("  [best]" if best else ""))


def train(store: Path, frames: int = 20, out: Path = Path("runs/k20"), epochs: int = 12, batch_size: int = 16,
          lr: float = 0.05, loss: str = "lovasz", width: int | None = None, depth: int | None = None,
          preset: str | None = None, device: str = "auto", seed: int = 0, workers: int = 0, resume: bool = False,
          cache: bool = False, overwrite: bool = False, console: Console | None = None, ddp: bool = False,
          coords: bool | None = None, schedule: str = "plateau") -> dict:
    """Train on store's `inputs/k{frames}` (train split), validate on its val split every epoch.

    width/depth/coords override the preset ('small' when none is given: width 8, depth 4; see
    occnet.model). schedule: 'plateau' (the paper's: lr x0.9 when val mIoU stalls) or 'cosine'
    (per epoch, from lr down to lr x COSINE_FLOOR at the last epoch: for short budgets).
    Returns a summary dict: out, epochs_done, best_val_miou, best_epoch, last (the final
    metrics line), interrupted. ddp: join torchrun's process group (see the module doc).
    """
    console = console or Console()
    if not ddp:
        return _train(store, frames, out, epochs, batch_size, lr, loss, width, depth, preset, seed, workers, resume,
                      cache, overwrite, console, D.Dist(), resolve_device(device), coords, schedule)
    dist_, dev = D.init(resolve_device(device))
    try:
        if not dist_.main:
            console = Console(quiet=True)
        return _train(store, frames, out, epochs, batch_size, lr, loss, width, depth, preset, seed, workers, resume,
                      cache, overwrite, console, dist_, dev, coords, schedule)
    finally:
        D.close(dist_)


def _train(store, frames, out, epochs, batch_size, lr, loss, width, depth, preset, seed, workers, resume,
           cache, overwrite, console, dist_: D.Dist, dev: torch.device, coords: bool | None = None,
           schedule: str = "plateau") -> dict:
    main, world = dist_.main, dist_.world_size
    store, out = Path(store), Path(out)
    if loss not in LOSSES:
        raise DataError(f"--loss {loss}: unknown loss; expected one of {', '.join(LOSSES)}")
    if schedule not in SCHEDULES:
        raise DataError(f"--schedule {schedule}: unknown schedule; expected one of {', '.join(SCHEDULES)}")
    if preset is not None and preset not in PRESETS:
        raise DataError(f"--preset {preset}: unknown preset; expected one of {', '.join(PRESETS)}")
    g, attrs, grid = open_store(store, frames)
    n_split = {s: len(split_indices(g, s)) for s in ("train", "val", "test")}
    for s in ("train", "val"):
        if n_split[s] == 0:
            raise DataError(f"{store}: no {s} frames in frames/split (found {n_split}); need train and val")
    hp = dict(PRESETS[preset or "small"])
    hp.update({k: v for k, v in (("width", width), ("depth", depth), ("coords", coords)) if v is not None})
    if batch_size % world:
        raise DataError(f"--batch-size {batch_size}: the global batch must divide evenly over {world} DDP processes")
    amp = dev.type == "cuda"

    # out/: a run there needs resume or overwrite
    existing = [f for f in RUN_FILES if (out / f).exists()]
    if resume and not (out / "last.pt").exists():
        raise DataError(f"{out / 'last.pt'}: nothing to resume (found {existing or 'no run'} in {out})")
    if existing and not resume and not overwrite:
        raise DataError(f"{out}: already holds a run ({', '.join(existing)}); pass --resume or --overwrite")
    D.barrier(dist_)  # every rank has looked at out/ before rank 0 changes it
    if main:
        if existing and not resume:
            for f in existing:
                (out / f).unlink()
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    net = model = UNet(in_channels=1, n_classes=len(CLASS_NAMES), **hp).to(dev)
    if world > 1:  # global-batch BatchNorm statistics (same parameters and state_dict keys)
        net = model = D.convert_batchnorm(net, dev)
    cfg = {
        "store": str(store.resolve()),
        "store_identity": {"scenes": attrs.get("scenes"), "frames": attrs.get("frames"), "grid": attrs.get("grid"),
                           "schema_version": attrs.get("schema_version"), "version": attrs.get("version"),
                           "n_frames": int(g["labels"].shape[0]), "split_frames": n_split},
        "frames": int(frames), "in_channels": 1, "grid": grid.to_dict(), "class_names": list(CLASS_NAMES),
        "model": model.hparams(), "preset": preset, "epochs": int(epochs), "batch_size": int(batch_size),
        "lr": float(lr), "momentum": MOMENTUM, "scheduler": scheduler_config(schedule, epochs, lr),
        "loss": loss, "augment": {"hflip_p": 0.5}, "seed": int(seed), "workers": int(workers), "cache": bool(cache),
        "device": str(dev), "amp": amp, "torch": torch.__version__,
    }
    if dist_.active:
        cfg["ddp"] = {"world_size": world, "backend": dist_.backend, "batch_per_rank": batch_size // world}
    opt = torch.optim.SGD(model.parameters(), lr=lr, momentum=MOMENTUM)
    sched = make_scheduler(opt, cfg["scheduler"])
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    start, best, best_epoch = 0, -1.0, 0
    if resume:
        try:
            ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        except Exception as e:  # truncated / not a checkpoint: one line, not a traceback
            raise DataError(f"{out / 'last.pt'}: cannot load checkpoint ({type(e).__name__}: {e}); "
                            f"start over with --overwrite") from None
        _check_same(ck["config"], cfg, out / "last.pt")
        if ck["config"].get("store_identity", {}).get("scenes") != cfg["store_identity"]["scenes"]:
            console.print(f"[yellow]warning: {store} lists other scenes than the store last.pt was trained on[/]")
        cfg["class_weights"] = ck["config"].get("class_weights")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        if amp and ck.get("scaler"):
            scaler.load_state_dict(ck["scaler"])
        start, best, best_epoch = ck["epoch"], ck["best"], ck["best_epoch"]
        _set_rng_state(ck["rng"])
        # drop metric lines of epochs after the checkpoint (an interrupted save)
        lines = (out / "metrics.jsonl").read_text().splitlines() if (out / "metrics.jsonl").exists() else []
        if main:
            (out / "metrics.jsonl").write_text("".join(l + "\n" for l in lines if json.loads(l)["epoch"] <= start))
        console.print(f"resuming {out} after epoch {start} (best val mIoU {best:.4f} at epoch {best_epoch})")
    if loss == "wce" and cfg.get("class_weights") is None:
        counts = class_counts(g, split_indices(g, "train"))
        cfg["class_weights"] = class_weights(counts)
        cfg["class_weights_method"] = f"N/(3 n_c) from train-split label counts {counts.tolist()}"
    if main:
        (out / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    loss_fn = make_loss(loss, cfg.get("class_weights"), dev)
    if dist_.active:  # DDP averages the gradients over ranks; `net` is the bare module (eval, state_dict)
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)

    share = dict(rank=dist_.rank, world_size=world)
    train_ds = FrameStream(store, frames, "train", train=True, seed=seed, cache=cache, **share)
    val_ds = FrameStream(store, frames, "val", train=False, seed=seed, cache=cache, **share)
    pin = dev.type == "cuda"
    train_dl = make_loader(train_ds, batch_size // world, workers, pin)
    val_dl = make_loader(val_ds, batch_size // world, workers, pin)
    console.print(f"training {out}: K={frames}, {n_split['train']} train / {n_split['val']} val frames, "
                  f"model {cfg['model']}, loss {loss}, device {dev}{' (amp)' if amp else ''}")

    last, interrupted, done = None, False, start
    epoch = start
    try:
        for epoch in range(start, epochs):
            train_ds.set_epoch(epoch)
            model.train()
            lr_now = opt.param_groups[0]["lr"]
            t0, tot, n = time.time(), 0.0, 0
            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          console=console, transient=True) as prog:
                task = prog.add_task(f"epoch {epoch + 1}/{epochs}", total=len(train_ds))
                for x, y in train_dl:
                    x = x.to(dev, non_blocking=True).float().unsqueeze(1)
                    y = y.to(dev, non_blocking=True).long()
                    with torch.autocast(dev.type, enabled=amp):
                        z = model(x)
                    l = loss_fn(z.float(), y)
                    opt.zero_grad(set_to_none=True)
                    scaler.scale(l).backward()
                    scaler.step(opt)
                    scaler.update()
                    tot, n = tot + l.item() * len(x), n + len(x)
                    rate = n * world / (time.time() - t0)
                    prog.update(task, advance=len(x) * world,
                                description=f"epoch {epoch + 1}/{epochs} loss {tot / n:.4f} {rate:.0f} samples/s")
            train_s = time.time() - t0
            tot, n = D.all_sum(dist_, [tot, n]).tolist()
            n = int(n)
            cm = D.all_sum(dist_, evaluate(net, val_dl, dev, amp), torch.int64).numpy()  # summed, then IoU
            s = metrics.summary(cm)
            if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                sched.step(s["miou"])
            else:
                sched.step()
            last = {"epoch": epoch + 1, "train_loss": tot / max(n, 1), "val_iou": s["iou"], "val_miou": s["miou"],
                    "lr": lr_now, "samples_per_s": n / train_s, "seconds": time.time() - t0}
            improved = s["miou"] > best
            if improved:
                best, best_epoch = s["miou"], epoch + 1
            ck = {"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                  "scaler": scaler.state_dict() if amp else None, "epoch": epoch + 1, "best": best,
                  "best_epoch": best_epoch, "rng": _rng_state(), "config": cfg, "metrics": last}
            # metrics first, last.pt last: an interrupted save re-runs the epoch on resume
            if main:
                with open(out / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(last) + "\n")
                if improved:
                    save_atomic(ck, out / "best.pt")
                save_atomic(ck, out / "last.pt")
            done = epoch + 1
            console.print(_summary_line(last, epochs, improved))
    except KeyboardInterrupt:
        interrupted = True
        for f in ("last.pt.tmp", "best.pt.tmp") if main else ():
            (out / f).unlink(missing_ok=True)
        console.print(f"[yellow]interrupted in epoch {epoch + 1}; " + (
            f"{out / 'last.pt'} holds epoch {done}; continue with --resume[/]" if done else "no epoch completed[/]"))
    return {"out": str(out), "epochs_done": int(done), "best_val_miou": best if best >= 0 else None,
            "best_epoch": best_epoch, "last": last, "interrupted": interrupted,
            "best_path": str(out / "best.pt"), "last_path": str(out / "last.pt")}
