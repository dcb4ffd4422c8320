"""The TrainConfig of a run from its options, checked against the store (what `occ train` builds and
occnet.learn.train.train takes), and the record of a pretrained checkpoint a run starts from.

The options are the flags of `occ train` under their own names; what the record holds beyond them
is read from the store (its identity, grid and build record) or derived (the UNet hyperparameters
from preset / width / depth / coords, the schedule from schedule / epochs / lr, the device that
`auto` resolves to). A DDP run's layout (`ddp`) and its rank's device are filled in by train().
"""
from __future__ import annotations

import math
from pathlib import Path

import torch

from labelgen.common.errors import ConfigError, DataError, check_int
from labelgen.common.hashing import sha256_file
from labelgen.grid import GridSpec
from occnet.learn.augment import augment_config
from occnet.learn.checkpoint import load_checkpoint
from occnet.learn.config import DEFAULT_BATCH, DEFAULT_LR, HFLIP_P, TrainConfig
from occnet.learn.data import open_store, store_identity
from occnet.learn.inputs import DEFAULT_INPUTS, channel_count
from occnet.learn.model import DEFAULT_PRESET, HPARAM_RANGE, PRESETS, UNet, hparams
from occnet.learn.objective import LOSSES, SCHEDULES, _choice, resolve_device, scheduler_config


def train_config(store, frames: int = 20, epochs: int = 12, batch_size: int = DEFAULT_BATCH, lr: float = DEFAULT_LR,
                 loss: str = "lovasz", schedule: str = "plateau", preset: str | None = None, width: int | None = None,
                 depth: int | None = None, coords: bool | None = None, seed: int = 0, loader_workers: int = 0,
                 cache: bool = False, device: str = "auto", threads: int | None = None, channels_last: bool = False,
                 init: Path | None = None, aug_dropout: float = 0.0, aug_clutter: float = 0.0,
                 aug_rotate: float = 0.0, aug_shift: float = 0.0, teacher: Path | None = None,
                 distill_temperature: float | None = None, distill_weight: float | None = None,
                 inputs: str = DEFAULT_INPUTS) -> TrainConfig:
    """The TrainConfig of training on store's `inputs/k{frames}` (train split; val split every epoch).

    width/depth/coords override the preset (DEFAULT_PRESET, 'fast', when none is given; see
    occnet.learn.model). schedule: 'plateau' (the paper's: lr x0.9 when val mIoU stalls) or 'cosine'
    (per epoch, from lr down to lr x COSINE_FLOOR at the last epoch: for short budgets).
    init: a checkpoint of occnet.learn.train whose weights (model state only) the run starts from, with
    a fresh optimizer and schedule at epoch 0 (fine-tuning, e.g. a synthetic-trained net on a
    user's real store); it must have this run's grid, input depth and architecture (another K is
    allowed: one binary grid per frame either way); the config records it (init_record).
    aug_dropout (probability), aug_clutter (clusters per frame), aug_rotate (degrees), aug_shift
    (metres): the transfer augmentations of the train stream (occnet.learn.augment), off at 0; `augment`
    records those that are on. threads: torch's intra-op threads (None: its default, every core);
    channels_last: the net in NHWC memory format (both change only the speed and the float rounding).
    teacher: a calibrated checkpoint of this grid and K whose probabilities are soft targets beside
    the labels (occnet.learn.distill: distill_weight x T^2 x KL at temperature T = distill_temperature);
    `distill` records it (T and the weight default to 1; either without a teacher is refused). inputs: the net's input channels (occnet.learn.inputs: "radar", the binary
    grid alone; "radar+visibility", with its ray-traced free corridor), in the config and so the checkpoint.
    ConfigError / DataError naming the first option the store or the code does not accept.
    """
    for name, v in (("distill_temperature", distill_temperature), ("distill_weight", distill_weight)):
        if teacher is None and v is not None:  # it would be ignored
            raise ConfigError(f"{name} {v!r}: distillation needs a teacher; pass --teacher CKPT", param=name, value=v)
    for name, v, lo in (("threads", threads, 1), ("epochs", epochs, 1), ("batch_size", batch_size, 1),
                        ("width", width, 1), ("depth", depth, 1), ("loader_workers", loader_workers, 0)):
        if v is not None:
            check_int(name, v, lo)
    for name, v in (("width", width), ("depth", depth)):  # a larger net would train into a checkpoint no one loads
        if v is not None and v > HPARAM_RANGE[name][1]:
            raise ConfigError(f"{name} {v}: expected an integer in [1, {HPARAM_RANGE[name][1]}], the sizes a "
                              f"checkpoint may ask for", param=name, value=v)
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr < 0:
        raise ConfigError(f"lr {lr!r}: expected a number >= 0 (0: the weights stay as they start)", param="lr", value=lr)
    dev = resolve_device(device)
    store = Path(store)
    aug = {"hflip_p": HFLIP_P, **augment_config(aug_dropout, aug_clutter, aug_rotate, aug_shift)}
    n_in = channel_count(inputs)
    _choice("loss", loss, LOSSES)
    _choice("schedule", schedule, SCHEDULES)
    if preset is not None:
        _choice("preset", preset, tuple(PRESETS))
    g, attrs, grid = open_store(store, frames)
    # with the store's build record: how inputs are made, so occ predict makes them the same way
    ident = {**store_identity(store, g), "build": g.attrs.asdict().get("build")}
    n_split = ident["split_frames"]
    for s in ("train", "val"):
        if n_split[s] == 0:
            raise DataError(f"{store}: no {s} frames in frames/split (found {n_split}); need train and val")
    preset = preset or DEFAULT_PRESET
    hp = dict(PRESETS[preset])
    hp.update({k: v for k, v in (("width", width), ("depth", depth), ("coords", coords)) if v is not None})
    cfg = TrainConfig(store=str(store.resolve()), store_identity=ident, frames=int(frames), grid=grid.to_dict(),
                      model=hparams(in_channels=n_in, **hp), in_channels=n_in,
                      inputs=inputs, preset=preset, epochs=int(epochs),
                      batch_size=int(batch_size), lr=float(lr), scheduler=scheduler_config(schedule, epochs, lr),
                      loss=loss, augment=aug, seed=int(seed), loader_workers=int(loader_workers), cache=bool(cache),
                      device=str(dev), amp=dev.type == "cuda", torch=str(torch.__version__), threads=threads,
                      channels_last=True if channels_last else None)
    if init is not None:
        cfg = cfg.replace(init=init_record(init, cfg)[0])
    if teacher is not None:
        from occnet.learn.distill import load_teacher
        distill_temperature = 1.0 if distill_temperature is None else distill_temperature
        distill_weight = 1.0 if distill_weight is None else distill_weight
        for name, v, lo in (("distill_temperature", distill_temperature, "> 0"), ("distill_weight", distill_weight, ">= 0")):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or \
                    not (v > 0 if lo == "> 0" else v >= 0):
                raise ConfigError(f"{name} {v!r}: expected a number {lo}", param=name, value=v)
        cfg = cfg.replace(distill=load_teacher(teacher, cfg, distill_temperature, distill_weight)[1])
    return cfg


def init_record(path, cfg: TrainConfig) -> tuple[dict, dict]:
    """The pretrained checkpoint at path (occnet.learn.checkpoint.load_checkpoint: digest checked), checked
    against run cfg -> (config.json's `init` record, its model state). DataError naming the file when
    its grid, input depth or architecture differ from the run's (another K is allowed)."""
    path = Path(path)
    ck = load_checkpoint(path)
    c = ck.get("config")
    if not isinstance(c, dict) or not isinstance(c.get("grid"), dict) or not isinstance(c.get("model"), dict):
        raise DataError(f"{path}: not an occnet.learn.train checkpoint (its config has no grid or model)")
    if GridSpec.from_dict(c["grid"]) != GridSpec.from_dict(cfg.grid):
        raise DataError(f"{path}: checkpoint grid {c['grid']} differs from this run's {cfg.grid} (the store's grid); "
                        f"--init needs a net trained on this grid")
    in_ch = c.get("in_channels", c["model"].get("in_channels", 1))
    if in_ch != cfg.in_channels or c["model"].get("in_channels", 1) != cfg.model["in_channels"]:
        raise DataError(f"{path}: checkpoint in_channels {in_ch} differs from this run's {cfg.in_channels}; "
                        f"--init needs a net of this input depth")
    if c.get("inputs", DEFAULT_INPUTS) != cfg.inputs:  # same depth, other channels: weights of another meaning
        raise DataError(f"{path}: checkpoint inputs {c.get('inputs', DEFAULT_INPUTS)!r} differ from this run's "
                        f"{cfg.inputs!r}; --init needs a net of these --inputs")
    if c["model"] != cfg.model:
        raise DataError(f"{path}: checkpoint model {c['model']} differs from this run's {cfg.model}; set --width, "
                        f"--depth, --preset and --coords to the checkpoint's")
    try:  # the config matches; the weights must fit it too (a hand-edited or foreign file may not)
        UNet(**cfg.model).load_state_dict(ck["model"])
    except (RuntimeError, TypeError, ValueError) as e:
        raise DataError(f"{path}: checkpoint weights do not fit its model {c['model']} "
                        f"({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
    rec = {"checkpoint": str(path.resolve()), "sha256": sha256_file(path), "frames": c.get("frames"),
           "store": c.get("store"), "epoch": ck.get("epoch")}
    return rec, ck["model"]


def init_state(cfg: TrainConfig) -> dict | None:
    """The model state of the checkpoint cfg.init records (None without init), checked again against cfg;
    DataError when the file changed since the config was made (another sha256)."""
    if cfg.init is None:
        return None
    rec, state = init_record(cfg.init["checkpoint"], cfg)
    if rec["sha256"] != cfg.init["sha256"]:
        raise DataError(f"{cfg.init['checkpoint']}: changed since the run's config recorded it (sha256 "
                        f"{rec['sha256'][:12]}, recorded {cfg.init['sha256'][:12]}); make the config again")
    return state
