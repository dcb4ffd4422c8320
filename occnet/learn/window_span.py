"""How long a net's K-sweep windows last, in its training store and in another input (seconds).

A net sees K sweeps; what it learnt depends on how much time they span (ego motion, how far the
clusters smear), so a keyframe net (2 Hz) fed 13 Hz sweeps, or the reverse, is outside what it was
trained on. `occ predict` (a dataroot's sweeps) and `occ eval` (a store's frames) compare the spans
here and refuse more than WINDOW_FACTOR apart unless told otherwise.
"""
from __future__ import annotations

import numpy as np

from labelgen.common.errors import ConfigError
from labelgen.store import read_array

WINDOW_FACTOR = 2.0
NOMINAL_PERIOD_S = {"all": 1 / 13, "keyframes": 0.5}  # ARS408 sweeps at ~13 Hz; nuScenes keyframes at 2 Hz


def median_period_s(timestamps_by_track) -> float | None:
    """Median interval (s) between consecutive timestamps (microseconds) of each track."""
    d = [np.diff(np.asarray(t, np.int64)) for t in timestamps_by_track if len(t) > 1]
    d = np.concatenate(d) if d else np.zeros(0, np.int64)
    d = d[d > 0]
    return float(np.median(d)) / 1e6 if d.size else None


def store_period_s(g) -> float | None:
    """Sweep period (s) of a store's windows: the median interval of its target frames per scene and radar
    over the store's stride (targets are every stride-th sweep); None with too few frames to tell."""
    ts = read_array(g, "frames/timestamp").astype(np.int64)
    key = read_array(g, "frames/scene").astype(np.int64) * 256 + read_array(g, "frames/channel").astype(np.int64)
    p = median_period_s([ts[key == k] for k in np.unique(key)])
    return p / int(g.attrs.asdict().get("stride") or 1) if p else None


def training_period_s(net_cfg: dict) -> float:
    """Sweep period (s) of the net's training windows: measured on its training store when it is there,
    else the nominal period of its sweeps mode."""
    b = net_cfg.get("build") or (net_cfg.get("store_identity") or {}).get("build") or {}
    try:
        from labelgen.store import open_store
        p = store_period_s(open_store(net_cfg["store"]))
        if p:
            return p
    except Exception:  # the training store moved or is gone: the nominal period of its mode
        pass
    return NOMINAL_PERIOD_S[net_cfg.get("trained_sweeps") or b.get("sweeps", "all")]


def check_span(k: int, p_train: float, p_input: float | None, what: str) -> dict:
    """The window durations (s) of K sweeps at the training and the input period; ConfigError (one line,
    `what` naming the input: "(keyframes) of DATAROOT") when they differ by more than WINDOW_FACTOR."""
    out = {"frames": k, "train_window_s": k * p_train, "input_window_s": k * p_input if p_input else None,
           "factor": WINDOW_FACTOR}
    if p_input and max(p_input / p_train, p_train / p_input) > WINDOW_FACTOR:
        raise ConfigError(f"K={k} sweeps {what} span {k * p_input:.2f} s but the net was "
                          f"trained on {k * p_train:.2f} s windows (more than {WINDOW_FACTOR:g}x apart); use a net "
                          f"trained in this regime or pass --allow-window-mismatch", param="window", value=k)
    return out
