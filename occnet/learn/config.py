"""TrainConfig: what a training run is, exactly as runs/NAME/config.json holds it.

The same record goes into every checkpoint (`config`), and `--resume` reloads it from last.pt.
Keys and their order are those of config.json; `init`, `distill`, `ddp`, `class_weights` and
`class_weights_method` appear only when set (a run from random weights, without a teacher, a
single-process run, a loss without class weights), as in files written before. `augment` holds hflip_p and, only when
on, the transfer augmentations' values (occnet.learn.augment.AUG_KEYS). `inputs` names the net's input
channels (occnet.learn.inputs); a record without it is of a radar-only net.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from labelgen.grid import CLASS_NAMES

MOMENTUM = 0.9
DEFAULT_LR = 0.05       # SGD learning rate (paper)
DEFAULT_BATCH = 16
HFLIP_P = 0.5           # horizontal-flip augmentation probability (occnet.learn.data.FrameStream)


def run_dir(k: int, runs="runs") -> Path:
    """The run folder training at K writes by default, and where evaluation finds that net: runs/k{K}."""
    return Path(runs) / f"k{int(k)}"


_OMIT_WHEN_NONE = ("init", "distill", "ddp", "class_weights", "class_weights_method", "threads", "channels_last")


@dataclass(frozen=True)
class TrainConfig:
    """One training run, as occnet.learn.train.train takes it (made from the options, checked against the
    store, by occnet.learn.train_config.train_config). store: resolved store path; store_identity:
    occnet.learn.data.store_identity; grid: GridSpec dict (metres); model: UNet kwargs; scheduler:
    occnet.learn.objective.scheduler_config; init: the pretrained checkpoint the weights started from
    (occnet.learn.train_config.init_record), or None."""

    store: str
    store_identity: dict
    frames: int
    grid: dict
    model: dict
    in_channels: int = 1
    inputs: str = "radar"           # occnet.learn.inputs: what the net takes ("radar" | "radar+visibility")
    class_names: list = field(default_factory=lambda: list(CLASS_NAMES))
    preset: str | None = None
    init: dict | None = None
    distill: dict | None = None   # the teacher of knowledge distillation (occnet.learn.distill.load_teacher), or None
    epochs: int = 12
    batch_size: int = DEFAULT_BATCH
    lr: float = DEFAULT_LR
    momentum: float = MOMENTUM
    scheduler: dict = field(default_factory=dict)
    loss: str = "lovasz"
    augment: dict = field(default_factory=lambda: {"hflip_p": HFLIP_P})
    seed: int = 0
    loader_workers: int = 0
    cache: bool = False
    device: str = "cpu"
    amp: bool = False
    torch: str = ""
    ddp: dict | None = None
    class_weights: list | None = None
    class_weights_method: str | None = None
    threads: int | None = None          # torch intra-op threads (None: torch's default, every core)
    channels_last: bool | None = None   # True: NHWC model (faster CPU convolutions, same net up to float rounding)

    _ORDER = ("store", "store_identity", "frames", "in_channels", "inputs", "grid", "class_names", "model", "preset",
              "init", "distill", "epochs", "batch_size", "lr", "momentum", "scheduler", "loss", "augment", "seed", "loader_workers",
              "cache", "device", "amp", "torch", "ddp", "class_weights", "class_weights_method", "threads",
              "channels_last")

    def to_dict(self) -> dict:
        """The config.json / checkpoint record (plain JSON types, config.json's key order)."""
        d = dataclasses.asdict(self)
        return {k: d[k] for k in self._ORDER if not (k in _OMIT_WHEN_NONE and d[k] is None)}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A config.json or checkpoint record, of this or an earlier version (unknown keys are dropped)."""
        names = {f.name for f in dataclasses.fields(cls)}
        d = {("loader_workers" if k == "workers" else k): v for k, v in d.items()}  # an earlier record's name
        return cls(**{k: v for k, v in d.items() if k in names})

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)
