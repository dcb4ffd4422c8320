"""Training the occupancy net as in the paper: SGD(0.05, momentum 0.9), Lovász-softmax loss,
lr x0.9 when val mIoU plateaus, horizontal-flip augmentation, val mIoU every epoch.

out/ holds config.json, metrics.jsonl (one JSON line per epoch), last.pt (every epoch) and
best.pt (best val mIoU), all written atomically. `resume=True` continues from last.pt and ends
where an uninterrupted run would (same weights and metrics on CPU). On CPU a run is
deterministic for a (seed, workers) pair; another worker count batches frames differently.

ddp=True (under torchrun): DistributedDataParallel over WORLD_SIZE processes. batch_size stays
the global batch (each rank takes batch_size / W frames of the same shuffled stream, see
occnet.learn.data), BatchNorm uses global-batch statistics (occnet.learn.distributed), the val confusion
matrix and the train loss are summed over ranks, and rank 0 alone prints and writes out/. With a
loss that is a per-frame mean (ce; wce when every frame has the same number of valid cells) the
run follows the single-process run of the same flags up to float rounding. Lovasz-softmax treats
the batch as one image; under DDP each rank's B/W frames are that image, so the objective is the
mean of the ranks' Lovasz losses, not the Lovasz loss of the global batch.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from labelgen.common.atomic import remove_stale_temporaries, write_text
from labelgen.common.errors import ConfigError, DataError, OccError, StoreError
from labelgen.grid import N_CLASSES
from labelgen.common.locks import output_lock
from occnet.learn import distributed
from occnet.learn import metrics
from occnet.learn.checkpoint import load_checkpoint, save_checkpoint
from occnet.learn.config import HFLIP_P, TrainConfig
from occnet.learn.data import FrameStream, class_counts, make_loader, open_store, split_indices
from occnet.learn.objective import class_weights, make_loss, make_optimizer, make_scaler, make_scheduler
from occnet.learn.model import UNet, class_codes
from occnet.learn.distill import run_teacher
from occnet.learn.train_config import init_state


class NonFiniteLoss(OccError):
    """The loss became NaN or infinite: the run stops before the step, keeping the last good checkpoint."""


RUN_FILES = ("config.json", "metrics.jsonl", "last.pt", "best.pt", "calibration.json", "reliability.png")


def net_batch(x: torch.Tensor, device) -> torch.Tensor:
    """A FrameStream batch (B, H, W) radar grids or (B, C, H, W) net inputs, uint8 -> (B, C, H, W) float on device."""
    x = x.to(device, non_blocking=True).float()
    return x.unsqueeze(1) if x.dim() == 3 else x


def train_step(model, batch, loss, optimizer, scaler, dist_: distributed.Dist | None = None, teacher=None) -> float:
    """One SGD step on batch (x uint8 (B, H, W) radar grids or (B, C, H, W) net inputs, y (B, H, W) class
    codes) -> the loss value.

    On the model's device; with an enabled scaler (CUDA) the forward runs under autocast and the
    loss is scaled, with a disabled one (CPU) it is a plain step. The loss sees float32 logits.
    A loss that is not finite (on any rank of dist_) takes no step and returns NaN: the weights
    stay the last good ones. teacher (occnet.learn.distill.Teacher): its distillation term on the same
    input is added to the loss.
    """
    dev = next(model.parameters()).device
    x = net_batch(batch[0], dev)
    y = batch[1].to(dev, non_blocking=True).long()
    with torch.autocast(dev.type, enabled=scaler.is_enabled()):
        z = model(x)
    value = loss(z.float(), y)
    if teacher is not None:
        value = value + teacher.loss(z.float(), teacher.logits(x), y)
    bad = not bool(torch.isfinite(value).item())
    if dist_ is not None and dist_.active:  # every rank skips together, or the others wait in all-reduce
        bad = bool(distributed.all_sum(dist_, [float(bad)])[0])
    if bad:
        return float("nan")
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(value).backward()
    scaler.step(optimizer)
    scaler.update()
    return value.item()


@torch.no_grad()
def evaluate(model, loader, device, amp: bool = False) -> np.ndarray:
    """(3, 3) confusion matrix (rows truth, cols prediction) over every frame the loader yields."""
    model.eval()
    cm = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    for x, y in loader:
        with torch.autocast(device.type, enabled=amp):
            z = model(net_batch(x, device))
        cm += metrics.confusion(class_codes(z).cpu().numpy(), y.numpy())
    return cm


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


def _model_hint(ck_model: dict) -> str:
    """How to rebuild a checkpoint's model record from the flags: the preset whose record it is, with the
    --width / --depth / --coords that differ from the preset's (a plain U-Net's record is `small`'s)."""
    from occnet.learn.model import PRESETS, hparams
    for name, hp in PRESETS.items():
        for w, d in ((hp["width"], hp["depth"]), (ck_model.get("width"), ck_model.get("depth"))):
            coords = bool(ck_model.get("coords", False))
            if w and d and hparams(ck_model.get("in_channels", 1), ck_model.get("n_classes", 3),
                                   **{**hp, "width": w, "depth": d, "coords": coords}) == ck_model:
                extra = "" if (w, d) == (hp["width"], hp["depth"]) else f" --width {w} --depth {d}"
                return f"resume with --preset {name}{extra}{' --coords' if coords else ''}"
    return "no preset builds that model, so this run cannot be resumed"


def _check_same(ck_cfg: dict, cfg: dict, path: Path):
    """Refuse to resume a checkpoint whose grid, K or model differ from this run's."""
    for key in ("grid", "frames", "in_channels", "model", "inputs"):
        if ck_cfg.get(key, "radar" if key == "inputs" else None) != cfg[key]:  # no inputs: a radar-only run
            hint = "use another --out or --overwrite"
            if key == "model":
                hint = _model_hint(ck_cfg.get("model") or {}) + ", or " + hint
            raise DataError(f"{path}: checkpoint {key} {ck_cfg.get(key)} differs from this run's {cfg[key]}; {hint}")
    # the stream and the objective of the epochs before: another value would continue another run
    for key in ("loss", "batch_size", "lr", "seed", "loader_workers"):
        if key in ck_cfg and ck_cfg[key] != cfg[key]:
            flag = "--" + key.replace("_", "-")
            raise DataError(f"{path}: checkpoint {key} {ck_cfg[key]!r} differs from this run's {cfg[key]!r}; resume "
                            f"with the same {flag}, or use another --out or --overwrite")
    same = ("sha256", "temperature", "weight")  # another teacher is another objective: not the run it continues
    old_d, new_d = ck_cfg.get("distill") or {}, cfg.get("distill") or {}
    if {k: old_d.get(k) for k in same} != {k: new_d.get(k) for k in same}:
        raise DataError(f"{path}: checkpoint distill {old_d or None} differs from this run's {new_d or None}; resume "
                        f"with the same --teacher, --distill-temperature and --distill-weight, or use another --out or --overwrite")
    old_aug = ck_cfg.get("augment", {"hflip_p": HFLIP_P})
    if old_aug != cfg["augment"]:  # another stream than the epochs before: not the run it continues
        raise DataError(f"{path}: checkpoint augment {old_aug} differs from this run's {cfg['augment']}; resume with "
                        f"the same --aug-dropout, --aug-clutter, --aug-rotate and --aug-shift, or use another --out "
                        f"or --overwrite")
    old, new = ck_cfg.get("scheduler") or {}, cfg["scheduler"]
    # a cosine schedule is laid out over epochs from lr: resuming it with others would bend it
    if old.get("type") != new["type"] or (new["type"].startswith("Cosine") and old != new):
        raise DataError(f"{path}: checkpoint scheduler {old} differs from this run's {new}; resume with the same "
                        f"--schedule, --epochs and --lr, or use another --out or --overwrite")


def _summary_line(m: dict, epochs: int, best: bool) -> str:
    iou = "  ".join(f"{k} {v:.3f}" if v is not None else f"{k} -" for k, v in m["val_iou"].items())
    return (f"epoch {m['epoch']}/{epochs}  loss {m['train_loss']:.4f}  val mIoU {m['val_miou']:.4f} ({iou})  "
            f"lr {m['lr']:.4g}  {m['samples_per_s']:.0f} samples/s  {m['seconds']:.1f} s" + ("  [best]" if best else ""))


# ----------------------------------------------------------------------------- the run
def train(config: TrainConfig, out: Path = Path("runs/k20"), resume: bool = False, overwrite: bool = False,
          console: Console | None = None, ddp: bool = False) -> dict:
    """Train the run `config` (occnet.learn.train_config.train_config: the options checked against the
    store) into out/, validating on the store's val split every epoch.

    resume: continue from out/last.pt, whose recorded config must be this one (grid, frames, model,
    augment, schedule; its class weights and init record are kept). With resume, last.pt holds the
    weights: config.init may be left out, or must be the checkpoint last.pt's run recorded (same
    sha256), else the run is refused. overwrite: replace a run in out/. ddp: join torchrun's process
    group (see the module doc); config.device becomes this rank's device and config.ddp the layout.
    Returns a summary dict: out, epochs_done, best_val_miou, best_epoch, last (the final metrics
    line), interrupted. config.threads (torch's intra-op threads) and config.channels_last change
    only the speed and the float rounding of the run (its reductions run in another order), so
    results are reproducible for the same values of both; on a 2-core CPU two runs of one thread
    each side by side beat one run of two threads (bench/train_layout.py), and channels_last speeds
    up the default net's convolutions.
    """
    # under torchrun only rank 0 writes the run folder, so only it holds the lock
    with output_lock(Path(out), "the run folder") if os.environ.get("RANK", "0") == "0" else contextlib.nullcontext():
        return _train_locked(config, Path(out), resume, overwrite, console or Console(), ddp)


def _train_locked(cfg: TrainConfig, out: Path, resume: bool, overwrite: bool, console: Console, ddp: bool) -> dict:
    """train() under its run folder's lock."""
    threads_before, numba_before = torch.get_num_threads(), numba.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)  # back to threads_before on return: the caller's process keeps its own
        # the visibility channel's ray tracer (numba, parallel over frames) keeps to the same budget
        numba.set_num_threads(min(cfg.threads, numba.config.NUMBA_NUM_THREADS))
    dev = torch.device(cfg.device)
    dist_, dev = distributed.init(dev) if ddp else (distributed.Dist(), dev)
    try:
        if not dist_.main:
            console = Console(quiet=True)
        if cfg.batch_size % dist_.world_size:
            raise ConfigError(f"batch_size {cfg.batch_size}: the global batch must divide evenly over "
                              f"{dist_.world_size} DDP processes", param="batch_size", value=cfg.batch_size)
        if dist_.active:
            cfg = cfg.replace(device=str(dev), ddp={"world_size": dist_.world_size, "backend": dist_.backend,
                                                    "batch_per_rank": cfg.batch_size // dist_.world_size})
        g, _, _ = open_store(cfg.store, cfg.frames)
        if cfg.init is not None and cfg.init["frames"] != cfg.frames:
            console.print(f"note: {cfg.init['checkpoint']} was trained with K={cfg.init['frames']}, this run trains "
                          f"K={cfg.frames} (same input shape: one binary grid per frame)")
        teacher = run_teacher(cfg)
        return _train(cfg, g, out, resume, overwrite, console, dist_, dev, None if resume else init_state(cfg),
                      teacher.to(dev) if teacher is not None else None)
    finally:
        distributed.close(dist_)
        torch.set_num_threads(threads_before)
        numba.set_num_threads(numba_before)


@dataclass
class _Run:
    """What the epochs of one run share."""
    cfg: TrainConfig
    out: Path
    net: torch.nn.Module      # the bare module: eval, state_dict
    model: torch.nn.Module    # what trains: net, or net under DistributedDataParallel
    opt: torch.optim.Optimizer
    sched: object
    scaler: torch.amp.GradScaler
    console: Console
    dist_: distributed.Dist
    dev: torch.device
    teacher: object = None    # occnet.learn.distill.Teacher, or None
    start: int = 0
    best: float = -1.0
    best_epoch: int = 0


def _prepare_out(out: Path, resume: bool, overwrite: bool, dist_: distributed.Dist) -> None:
    """out/: a run there needs resume or overwrite; with overwrite its files are removed. A folder without
    a checkpoint holds no run (a run stopped before its first epoch leaves config.json alone): started over."""
    if resume and overwrite:
        raise ConfigError(f"{out}: pass --resume (continue the run) or --overwrite (start it over), not both",
                          param="resume", value=True)
    existing = [f for f in RUN_FILES if (out / f).exists()]
    if resume and not (out / "last.pt").exists():
        raise DataError(f"{out / 'last.pt'}: nothing to resume (found {', '.join(existing) or 'no run'} in {out}: "
                        f"no epoch finished); run it without --resume")
    if not any(f in existing for f in ("last.pt", "best.pt")):
        overwrite = True  # no epoch finished: nothing there to keep
    if existing and not resume and not overwrite:
        raise DataError(f"{out}: already holds a run ({', '.join(existing)}); pass --resume or --overwrite")
    distributed.barrier(dist_)  # every rank has looked at out/ before rank 0 changes it
    if dist_.main:
        if existing and not resume:
            for f in existing:
                (out / f).unlink()
        out.mkdir(parents=True, exist_ok=True)
        for f in RUN_FILES:
            remove_stale_temporaries(out / f)


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _setup(cfg: TrainConfig, out: Path, console: Console, dist_: distributed.Dist, dev: torch.device,
           init_state: dict | None = None) -> _Run:
    """Seeded model (initialised first, so the seed fixes its weights; then init_state's weights
    when given), optimizer, schedule, scaler."""
    _seed(cfg.seed)
    net = UNet(**cfg.model)
    if init_state is not None:
        net.load_state_dict(init_state)
    net = net.to(dev)
    if dist_.world_size > 1:  # global-batch BatchNorm statistics (same parameters and state_dict keys)
        net = distributed.convert_batchnorm(net, dev)
    if cfg.channels_last:  # same parameters and state_dict keys; checkpoints load into either layout
        net = net.to(memory_format=torch.channels_last)
    opt = make_optimizer(net, cfg.lr)
    return _Run(cfg, out, net, net, opt, make_scheduler(opt, cfg.scheduler), make_scaler(dev), console, dist_, dev)


def _resume(r: _Run) -> None:
    """Load last.pt into r (weights, optimizer, schedule, scaler, RNG, best so far) and cut
    metrics.jsonl back to its epoch."""
    path = r.out / "last.pt"
    ck = load_checkpoint(path, hint="start over with --overwrite")  # cut, garbage, a flipped weight: one line
    if not isinstance(ck.get("config"), dict):
        raise StoreError(f"{path}: not an occnet.learn.train checkpoint (no config record); start over with --overwrite")
    _check_same(ck["config"], r.cfg.to_dict(), path)
    if ck["config"].get("store_identity", {}).get("scenes") != r.cfg.store_identity["scenes"]:
        r.console.print(f"[yellow]warning: {r.cfg.store} lists other scenes than the store last.pt was trained on[/]")
    old_init = ck["config"].get("init")
    if r.cfg.init is not None and (old_init or {}).get("sha256") != r.cfg.init["sha256"]:
        raise DataError(f"{path}: its run started from {old_init['checkpoint'] if old_init else 'random weights'}, "
                        f"not --init {r.cfg.init['checkpoint']}; resume without --init (last.pt holds the weights), "
                        f"or use another --out or --overwrite")
    r.cfg = r.cfg.replace(class_weights=ck["config"].get("class_weights"), init=old_init)
    try:  # a hand-edited or foreign last.pt: one line, not a traceback from deep in torch
        r.net.load_state_dict(ck["model"])
        r.opt.load_state_dict(ck["optimizer"])
        r.sched.load_state_dict(ck["scheduler"])
        if r.cfg.amp and ck.get("scaler"):
            r.scaler.load_state_dict(ck["scaler"])
        r.start, r.best, r.best_epoch = int(ck["epoch"]), float(ck["best"]), int(ck["best_epoch"])
        _set_rng_state(ck["rng"])
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as e:
        raise StoreError(f"{path}: cannot resume from this checkpoint ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200] if str(e) else ''}); start over with --overwrite") from None
    # drop metric lines of epochs after the checkpoint (an interrupted save)
    f = r.out / "metrics.jsonl"
    lines = f.read_text().splitlines() if f.exists() else []
    if r.dist_.main:
        write_text(f, "".join(line + "\n" for line in lines if json.loads(line)["epoch"] <= r.start))
    r.console.print(f"resuming {r.out} after epoch {r.start} (best val mIoU {r.best:.4f} at epoch {r.best_epoch})")


def _with_class_weights(cfg: TrainConfig, g) -> TrainConfig:
    """wce: inverse-frequency weights from the train split (unless a resumed run brought them)."""
    if cfg.loss != "wce" or cfg.class_weights is not None:
        return cfg
    counts = class_counts(g, split_indices(g, "train"))
    return cfg.replace(class_weights=class_weights(counts),
                       class_weights_method=f"N/(3 n_c) from train-split label counts {counts.tolist()}")


def _train(cfg: TrainConfig, g, out: Path, resume: bool, overwrite: bool, console: Console, dist_: distributed.Dist,
           dev: torch.device, init_state: dict | None = None, teacher=None) -> dict:
    _prepare_out(out, resume, overwrite, dist_)
    r = _setup(cfg, out, console, dist_, dev, init_state)
    r.teacher = teacher
    if resume:
        _resume(r)
    r.cfg = _with_class_weights(r.cfg, g)
    if dist_.main:
        write_text(out / "config.json", json.dumps(r.cfg.to_dict(), indent=2) + "\n")
    loss_fn = make_loss(r.cfg.loss, r.cfg.class_weights, dev)
    if dist_.active:  # DDP averages the gradients over ranks
        r.model = torch.nn.parallel.DistributedDataParallel(r.net, device_ids=[dev.index] if dev.type == "cuda" else None)
    share = dict(rank=dist_.rank, world_size=dist_.world_size)
    train_ds = FrameStream(cfg.store, cfg.frames, "train", train=True, seed=cfg.seed, cache=cfg.cache,
                           augment=cfg.augment, inputs=cfg.inputs, **share)
    val_ds = FrameStream(cfg.store, cfg.frames, "val", train=False, seed=cfg.seed, cache=cfg.cache,
                         inputs=cfg.inputs, **share)
    per_rank, pin = cfg.batch_size // dist_.world_size, dev.type == "cuda"
    loaders = (train_ds, make_loader(train_ds, per_rank, cfg.loader_workers, pin), make_loader(val_ds, per_rank, cfg.loader_workers, pin))
    n_split = cfg.store_identity["split_frames"]
    console.print(f"training {out}: K={cfg.frames}, {n_split['train']} train / {n_split['val']} val frames, "
                  f"inputs {cfg.inputs}, model {cfg.model}, loss {cfg.loss}, device {dev}{' (amp)' if cfg.amp else ''}"
                  + (f", augment {r.cfg.augment}" if len(r.cfg.augment) > 1 else "")
                  + (f", initialised from {r.cfg.init['checkpoint']}" if r.cfg.init else "")
                  + (f", distilled from {r.cfg.distill['teacher']} (T {r.cfg.distill['temperature']:g}, weight "
                     f"{r.cfg.distill['weight']:g})" if r.cfg.distill else ""))
    return _fit(r, loss_fn, *loaders)


def _train_epoch(r: _Run, epoch: int, loss_fn, train_ds, train_dl) -> tuple[float, int, float]:
    """One pass over the train split -> (summed loss x frames, frames, seconds), summed over ranks."""
    train_ds.set_epoch(epoch)
    r.model.train()
    world, epochs = r.dist_.world_size, r.cfg.epochs
    t0, tot, n = time.time(), 0.0, 0
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=r.console, transient=True) as prog:
        task = prog.add_task(f"epoch {epoch + 1}/{epochs}", total=len(train_ds))
        for x, y in train_dl:
            v = train_step(r.model, (x, y), loss_fn, r.opt, r.scaler, r.dist_, r.teacher)
            if not math.isfinite(v):  # stopped before the step: last.pt stays the last whole epoch
                raise NonFiniteLoss(
                    f"{r.out}: the training loss is not finite (NaN or inf) in epoch {epoch + 1}; stopped "
                    + (f"before its step: {r.out / 'last.pt'} holds epoch {epoch}, continue with --resume (a lower "
                       "--lr if it recurs)" if epoch else "in the first epoch: no checkpoint was written; try a lower --lr"))
            tot, n = tot + v * len(x), n + len(x)
            rate = n * world / (time.time() - t0)
            prog.update(task, advance=len(x) * world,
                        description=f"epoch {epoch + 1}/{epochs} loss {tot / n:.4f} {rate:.0f} samples/s")
    train_s = time.time() - t0
    tot, n = distributed.all_sum(r.dist_, [tot, n]).tolist()
    return tot, int(n), train_s


def _save_epoch(r: _Run, last: dict, improved: bool) -> None:
    """metrics first, last.pt last: an interrupted save re-runs the epoch on resume."""
    if not r.dist_.main:
        return
    ck = {"model": r.net.state_dict(), "optimizer": r.opt.state_dict(), "scheduler": r.sched.state_dict(),
          "scaler": r.scaler.state_dict() if r.cfg.amp else None, "epoch": last["epoch"], "best": r.best,
          "best_epoch": r.best_epoch, "rng": _rng_state(), "config": r.cfg.to_dict(), "metrics": last}
    f = r.out / "metrics.jsonl"
    write_text(f, (f.read_text() if f.exists() else "") + json.dumps(last) + "\n")
    if improved:
        save_checkpoint(ck, r.out / "best.pt")  # atomic, with the digest of its weights (occnet.learn.checkpoint)
    save_checkpoint(ck, r.out / "last.pt")


def _fit(r: _Run, loss_fn, train_ds, train_dl, val_dl) -> dict:
    """Epochs start .. cfg.epochs: train, validate, step the schedule, save; Ctrl-C keeps the last whole epoch."""
    out, last, interrupted, done, epoch = r.out, None, False, r.start, r.start
    try:
        for epoch in range(r.start, r.cfg.epochs):
            lr_now = r.opt.param_groups[0]["lr"]
            t0 = time.time()
            tot, n, train_s = _train_epoch(r, epoch, loss_fn, train_ds, train_dl)
            cm = distributed.all_sum(r.dist_, evaluate(r.net, val_dl, r.dev, r.cfg.amp), torch.int64).numpy()  # summed, then IoU
            s = metrics.summary(cm)
            if isinstance(r.sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                r.sched.step(s["miou"])
            else:
                r.sched.step()
            last = {"epoch": epoch + 1, "train_loss": tot / max(n, 1), "val_iou": s["iou"], "val_miou": s["miou"],
                    "lr": lr_now, "samples_per_s": n / train_s, "seconds": time.time() - t0}
            improved = s["miou"] > r.best
            if improved:
                r.best, r.best_epoch = s["miou"], epoch + 1
            _save_epoch(r, last, improved)
            done = epoch + 1
            r.console.print(_summary_line(last, r.cfg.epochs, improved))
    except KeyboardInterrupt:  # labelgen.common.atomic removed any half-written checkpoint
        interrupted = True
        r.console.print(f"[yellow]interrupted in epoch {epoch + 1}; " + (
            f"{out / 'last.pt'} holds epoch {done}; continue with --resume[/]" if done else "no epoch completed[/]"))
    best = r.best
    return {"out": str(out), "epochs_done": int(done), "best_val_miou": best if best >= 0 else None,
            "best_epoch": r.best_epoch, "last": last, "interrupted": interrupted,
            "best_path": str(out / "best.pt"), "last_path": str(out / "last.pt")}
