"""BuildConfig: everything that determines a dataset store's content (saved in its attributes), and its checks.
Its radar window is a WindowConfig (labelgen.window), which occ predict makes the same way."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .common.errors import ConfigError
from .grid import DEFAULT_GRID, GridSpec
from .lidar_gt import LabelParams
from .radar_input import RadarParams
from .window import WindowConfig

SPLIT_MODES = ("random", "official", "test")
INPUT_RADARS = ("self", "all")
SWEEP_MODES = ("all", "keyframes")


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines the store's content (saved in its attributes)."""

    frames: tuple = (20,)
    stride: int = 0                  # 0 means the largest K: non-overlapping windows, as the paper
    input_radars: str = "self"
    sweeps: str = "all"              # keyframes: as if the dataroot had no sweeps/ (2 Hz, the real scene's regime)
    split_by: str = "random"        # how scenes are assigned to splits: random | official | test
    val_fraction: float = 0.05       # paper: 80 / 5 / 15 by scene
    test_fraction: float = 0.15
    stratify: bool = True            # val and test (official: val) take each stratum's share (labelgen.scenes.scene_strata)
    seed: int = 0
    min_ego_travel: float = 5.0      # m over the scene; below it the ego "stands still" (paper drops those)
    labels: LabelParams = field(default_factory=LabelParams)
    radar: RadarParams = field(default_factory=RadarParams)
    grid: GridSpec = DEFAULT_GRID

    @property
    def k_max(self) -> int:
        return max(self.frames)

    @property
    def window_stride(self) -> int:
        return self.stride or self.k_max

    @property
    def window(self) -> WindowConfig:
        """The radar window of this build's target frames (labelgen.window)."""
        return WindowConfig(frames=tuple(self.frames), stride=self.window_stride, input_radars=self.input_radars,
                            sweeps=self.sweeps, radar=self.radar, grid=self.grid)

    def to_dict(self) -> dict:
        return {"frames": list(self.frames), "stride": self.window_stride, "input_radars": self.input_radars,
                "sweeps": self.sweeps,
                "split": self.split_by, "val_fraction": self.val_fraction, "test_fraction": self.test_fraction,
                "stratify": self.stratify, "seed": self.seed, "min_ego_travel": self.min_ego_travel, "labels": self.labels.to_dict(),
                "radar": self.radar.to_dict(), "grid": self.grid.to_dict()}


def validate_config(cfg: BuildConfig) -> None:
    """ConfigError naming the first parameter of `cfg` outside what a build accepts."""
    frames = ",".join(map(str, cfg.frames))
    if not cfg.frames or any(int(k) < 1 for k in cfg.frames):
        raise ConfigError(f"frames {frames}: expected positive integers, e.g. 1,5,10,20", param="frames", value=frames)
    if cfg.k_max > 255:
        raise ConfigError(f"frames {cfg.k_max}: at most 255 sweeps per window", param="frames", value=frames)
    if cfg.stride < 0:
        raise ConfigError(f"stride {cfg.stride}: expected a number of sweeps >= 1, or 0 for the largest K "
                          f"(non-overlapping windows)", param="stride", value=cfg.stride)
    if not math.isfinite(cfg.min_ego_travel) or cfg.min_ego_travel < 0:
        raise ConfigError(f"min_ego_travel {cfg.min_ego_travel}: expected a distance >= 0 in m", param="min_ego_travel",
                          value=cfg.min_ego_travel)
    for name, v, allowed in (("input_radars", cfg.input_radars, INPUT_RADARS), ("sweeps", cfg.sweeps, SWEEP_MODES),
                             ("split_by", cfg.split_by, SPLIT_MODES)):
        if v not in allowed:
            raise ConfigError(f"{name} {v!r}: expected one of {', '.join(allowed)}", param=name, value=v)
    for name, v in (("val_fraction", cfg.val_fraction), ("test_fraction", cfg.test_fraction)):
        if not 0.0 <= v < 1.0:
            raise ConfigError(f"{name} {v}: expected a share of the scenes in [0, 1)", param=name, value=v)
    if cfg.val_fraction + cfg.test_fraction >= 1.0:
        raise ConfigError(f"val_fraction {cfg.val_fraction} + --test-fraction {cfg.test_fraction}: "
                          f"expected a sum below 1 (the rest is the train split)", param="val_fraction",
                          value=cfg.val_fraction)
