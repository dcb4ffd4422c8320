"""Evaluation on the store's test split: the classical baselines and a trained occupancy net,
scored with occnet.learn.metrics (whole-split confusion matrix, per radar channel, per range band),
written as results/{name}_k{K}.json (atomically) with everything needed to recompute them,
and, for the ISMs and the net, the predictions of the few test frames the report's panels show.

Reads only the store (labelgen/SCHEMA.md) and, for the net, a checkpoint of occnet.learn.train.
Range bands use the cell-centre x (metres, sensor frame) of each grid row.
"""
from __future__ import annotations

import json
import math
import os  # noqa: F401  (tests interrupt the atomic rename through evaluate.os.replace)
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from labelgen.common.atomic import remove_stale_temporaries, write_text
from labelgen.common.hashing import sha256_file
from labelgen.common.errors import ConfigError, DataError, OccError
from labelgen.grid import CLASS_NAMES, RADAR_CHANNELS, GridSpec, range_bands
from occnet.eval import baselines
from occnet.learn import metrics
from occnet.learn.config import run_dir
from labelgen.store import read_array
from occnet.learn.store_frames import encode_codes, open_store, read_frames, split_indices, store_identity
from occnet.eval.figures import plot_frames_curve
from occnet.eval.ism_fit import SIGMA_GRID, fit_ism, ism_predict

BASELINES = ("delta", "gaussian", "raytrace")
MODELS = (*BASELINES, "net")  # what `models` names, in eval and map alike
ISMS = ("delta", "gaussian")
PANEL_CHANNELS = ("RADAR_FRONT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")  # the paper's 3 radar positions


# ----------------------------------------------------------------------------- scoring
def _clean(o):
    """JSON-safe: NaN/inf -> None, numpy -> python."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    return o


def score(pred: np.ndarray, labels: np.ndarray, channel: np.ndarray, channel_names, grid: GridSpec) -> dict:
    """Whole-split metrics, per radar channel and per range band (occnet.learn.metrics; IGNORE never counted).

    pred, labels: (n, rows, cols) uint8; channel (n,) index into channel_names. Each (channel, band)
    block is one metrics.confusion call; totals are sums of blocks (they partition the cells).
    """
    bands = range_bands(grid)
    chans = np.unique(channel)
    cms = np.zeros((len(chans), len(bands), 3, 3), np.int64)
    for a, c in enumerate(chans):
        sel = channel == c
        p, lab = pred[sel], labels[sel]
        for b, (_, r0, r1) in enumerate(bands):
            cms[a, b] = metrics.confusion(p[:, r0:r1], lab[:, r0:r1])
    name = (lambda c: channel_names[c] if c < len(channel_names) else f"channel{c}")
    return {"metrics": metrics.summary(cms.sum((0, 1))),
            "per_channel": {name(int(c)): {**metrics.summary(cms[a].sum(0)), "frames": int((channel == c).sum())}
                            for a, c in enumerate(chans)},
            "per_range": {bn: {**metrics.summary(cms[:, b].sum(0)), "rows": [r0, r1]}
                          for b, (bn, r0, r1) in enumerate(bands)}}


# ----------------------------------------------------------------------------- result files
def result_path(out, name: str, k: int) -> Path:
    return Path(out) / f"{name}_k{int(k)}.json"


def _check_free(path: Path, overwrite: bool):
    if path.exists() and not overwrite:
        raise DataError(f"{path}: result exists; pass --overwrite to replace it")


def write_json_atomic(path: Path, obj: dict) -> Path:
    """obj as indented JSON (NaN -> null) at path, written atomically (labelgen.common.atomic); first removes
    what killed earlier writers of this path left."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    return write_text(path, json.dumps(_clean(obj), indent=1) + "\n")


def _package_version() -> str:
    try:
        from importlib.metadata import version
        return version("occ")
    except Exception:
        return "unknown"


def _header(kind: str, name: str, k: int, ident: dict, n_test: int) -> dict:
    return {"name": f"{name}_k{k}", "kind": kind, "method": name, "K": int(k), "split": "test",
            "n_frames": int(n_test), "store": ident, "class_names": list(CLASS_NAMES),
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "package_version": _package_version()}


def panel_frames(g, test_idx: np.ndarray, channels: list[str], per_channel: int = 2) -> list[tuple[int, str]]:
    """Test frames the panels show: for each of front / back-left / back-right present in the test
    split, the frames at 1/3 and 2/3 of that channel's test frames (store order): spread out, not hand-picked."""
    ch = read_array(g, "frames/channel")[test_idx]
    want = [c for c in PANEL_CHANNELS if c in channels] or list(channels)
    out = []
    for name in want:
        sel = test_idx[ch == channels.index(name)]
        for q in range(1, per_channel + 1):
            if sel.size:
                out.append((int(sel[min(sel.size - 1, sel.size * q // (per_channel + 1))]), name))
    return sorted(set(out), key=out.index)[:6]


def panel_record(g, attrs: dict, test_idx: np.ndarray, pred: np.ndarray) -> dict:
    """The panel frames (in panel order), their channels and pred's class codes for them."""
    chosen = panel_frames(g, test_idx, list(attrs.get("channels", [])))
    pos = np.searchsorted(test_idx, [f for f, _ in chosen]).astype(np.int64)
    return {"frames": [f for f, _ in chosen], "channels": [c for _, c in chosen], "pred": encode_codes(pred[pos])}


# ----------------------------------------------------------------------------- entry points
def parse_models(models: str, all_models=MODELS) -> list[str]:
    """'all' (every one of `all_models`, in that order) or comma-separated names of MODELS -> the
    models, in the order given, each once; ConfigError naming `models` for an unknown or no name."""
    if str(models).strip() == "all":
        return list(all_models)
    names = list(dict.fromkeys(m.strip() for m in str(models).split(",") if m.strip()))
    bad = [m for m in names if m not in MODELS]
    if bad or not names:
        raise ConfigError(f"models {models!r}: expected comma-separated {', '.join(MODELS)}, or all",
                          param="models", value=models)
    return names


def check_checkpoint(checkpoint, load: bool = True) -> Path:
    """The checkpoint path, if it is a file (and, with `load`, loads as a checkpoint: StoreError
    otherwise); DataError naming it when it is not there."""
    from occnet.learn.checkpoint import folder_given
    checkpoint = Path(checkpoint)
    if line := folder_given(checkpoint):
        raise DataError(line)
    if not checkpoint.is_file():
        raise DataError(f"{checkpoint}: checkpoint not found; run occ train first (or pass --checkpoint)")
    if load:
        from occnet.learn.checkpoint import load_checkpoint
        load_checkpoint(checkpoint)  # a damaged or hostile file: refused now, before any evaluation
    return checkpoint


def checkpoint_frames(checkpoint) -> int:
    """K, the sweeps per input a checkpoint was trained with (check_checkpoint's errors where it is no checkpoint)."""
    from occnet.learn.checkpoint import load_checkpoint
    cfg = load_checkpoint(check_checkpoint(checkpoint, load=False)).get("config")
    if not isinstance(cfg, dict) or isinstance(cfg.get("frames"), bool) or not isinstance(cfg.get("frames"), int):
        raise DataError(f"{checkpoint}: checkpoint config lacks 'frames'; not an occnet.learn.train checkpoint")
    return int(cfg["frames"])


def load_ism_params(params_from, name: str, frames: int) -> baselines.ISMParams:
    """The ISM parameters chosen by an earlier evaluation: params_from is a results folder holding
    {name}_k{frames}.json (or that file itself), e.g. the synthetic study's, for a store without val."""
    f = Path(params_from)
    if f.is_dir():
        f = result_path(f, name, frames)
    try:
        res = json.loads(f.read_text())
        p = res["params"]
        if "K" in res and int(res["K"]) != int(frames):
            raise DataError(f"ism_params {f}: {name} ISM parameters chosen for K={res['K']}, not the K={frames} "
                            f"of the frames they would be applied to; pass the result of K={frames}",
                            param="ism_params", value=str(f))
        return baselines.ISMParams(**{k: p[k] for k in ("ism", "l_occ", "l_free", "tau_occ", "tau_free", "sigma_r", "sigma_theta_deg")})
    except FileNotFoundError:
        raise DataError(f"ism_params {f}: no such result file (evaluate the {name} ISM on a store with a val split "
                        "first)", param="ism_params", value=str(f)) from None
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise DataError(f"ism_params {f}: not an occ {name} ISM result ({type(e).__name__}: {e})",
                        param="ism_params", value=str(f)) from None


def evaluate_baseline(store, name: str, frames: int = 20, out=Path("results"), overwrite: bool = False,
                      *, sigma_grid=SIGMA_GRID, ism_params=None) -> dict:
    """Evaluate baseline `name` ('delta', 'gaussian', 'raytrace') with K = frames on the test split.

    ISMs: parameters and thresholds by grid search on the val split, or taken from an earlier
    result (`ism_params`: a results folder or file, see load_ism_params), then the test split
    is scored. Writes out/{name}_k{K}.json and returns its content.
    """
    if name not in BASELINES:
        raise DataError(f"baseline {name!r}: unknown; expected one of {', '.join(BASELINES)}", param="baseline", value=name)
    path = result_path(out, name, frames)
    _check_free(path, overwrite)
    g, attrs, grid = open_store(store, frames)
    test_idx = split_indices(g, "test")
    if test_idx.size == 0:
        raise DataError(f"{store}: no test frames in frames/split")
    t0 = time.perf_counter()
    res = _header("baseline", name, frames, store_identity(store, g), len(test_idx))
    timing = {}
    if name == "raytrace":
        inputs = read_frames(g, f"inputs/k{frames}", test_idx)
        baselines.raytrace_baseline(inputs[:1], grid)  # compile / load the numba cache outside the timing
        t = time.perf_counter()
        pred = baselines.raytrace_baseline(inputs, grid)
        timing["predict_s"] = time.perf_counter() - t
        res["params"] = {"origin_cell": list(grid.origin_cell()), "input": f"inputs/k{frames}",
                         "rule": "labelgen.raytrace: free before the first occupied input cell, that run occupied, unobserved after"}
    else:
        if ism_params is not None:
            p = load_ism_params(ism_params, name, frames)
            if p.ism != name:
                raise DataError(f"ism_params {ism_params}: parameters are for the {p.ism} ISM, not {name}",
                                param="ism_params", value=str(ism_params))
            record = {"params_from": str(ism_params), "val_frames": 0, "val": {"miou": None}, "table": []}
        else:
            val_idx = split_indices(g, "val")
            if val_idx.size == 0:
                raise DataError(f"{store}: no val frames in frames/split; the {name} ISM grid search needs the val "
                                "split (or pass --ism-params: a results folder with parameters chosen elsewhere)")
            t = time.perf_counter()
            p, record = fit_ism(g, val_idx, grid, frames, name, sigma_grid)
            timing["search_s"] = time.perf_counter() - t
        t = time.perf_counter()
        pred = ism_predict(g, test_idx, grid, frames, p)
        timing["predict_s"] = time.perf_counter() - t
        res["params"] = {**p.to_dict(), "prior_p": 0.5, "points": f"age < {frames}, sweep by sweep, oldest first",
                         "rule": baselines.ISM_RULE}
        res["search"] = record
        res["panels"] = panel_record(g, attrs, test_idx, pred)
    labels = read_frames(g, "labels", test_idx)
    channel = read_frames(g, "frames/channel", test_idx)
    res.update(score(pred, labels, channel, attrs.get("channels", RADAR_CHANNELS), grid))
    res.update(iou=res["metrics"]["iou"], miou=res["metrics"]["miou"])  # top-level copies for quick reading
    timing["total_s"] = time.perf_counter() - t0
    timing["fps"] = len(test_idx) / max(timing["predict_s"], 1e-9)
    res["timing"] = timing
    write_json_atomic(path, res)
    return _clean(res)


def _load_net(checkpoint, device: str):
    """(model, config, torch device) of an occnet.learn.train checkpoint; DataError when missing or unreadable."""
    checkpoint = check_checkpoint(checkpoint, load=False)  # load_model reads it
    from occnet.learn.model import load_model
    from occnet.learn.objective import resolve_device
    dev = resolve_device(device)
    try:
        model, cfg = load_model(checkpoint, dev)
    except OccError:  # already one line naming the file (damaged, not a checkpoint)
        raise
    except Exception as e:
        raise DataError(f"{checkpoint}: cannot load checkpoint ({type(e).__name__}: {e})") from None
    if "frames" not in cfg or "grid" not in cfg:
        raise DataError(f"{checkpoint}: checkpoint config lacks 'frames' or 'grid'; not an occnet.learn.train checkpoint")
    return model, cfg, dev


def check_net_on_store(cfg: dict, checkpoint, store, g, allow_window_mismatch: bool = False) -> dict:
    """A net's test on a store is a test: DataError (one line) when the store's test split holds a scene
    of the net's own train or val split (the same dataroot and version; names alone collide across
    worlds); ConfigError when the store's K-sweep windows span more than WINDOW_FACTOR longer or shorter
    than the net's training windows (occnet.learn.window_span), unless allow_window_mismatch.
    Returns the window record (spans in s)."""
    from occnet.learn.window_span import check_span, store_period_s, training_period_s
    here = g.attrs.asdict()
    net = cfg.get("store_identity") or {}
    same_root = (bool(net.get("dataroot")) and bool(here.get("dataroot")) and
                 Path(net["dataroot"]).resolve() == Path(here["dataroot"]).resolve() and
                 net.get("version") == here.get("version"))
    if same_root:
        test = set((here.get("split") or {}).get("test") or [])
        for split in ("train", "val"):
            seen = sorted(test & set((net.get("split") or {}).get(split) or []))
            if seen:
                raise DataError(f"{checkpoint}: the net was trained on {', '.join(seen[:3])}{' …' if len(seen) > 3 else ''} "
                                f"of {net['dataroot']} (its {split} split), which {store}'s test split holds; "
                                f"score it on a store whose test scenes it never saw")
    window = None
    if not allow_window_mismatch:
        sweeps = (here.get("build") or {}).get("sweeps", "all")
        window = check_span(int(cfg["frames"]), training_period_s(cfg), store_period_s(g), f"({sweeps}) of {store}")
    return window


def evaluate_checkpoint(store, checkpoint, out=Path("results"), device: str = "auto",
                        overwrite: bool = False, batch_size: int | None = None,
                        allow_window_mismatch: bool = False) -> dict:
    """Evaluate an occnet.learn.train checkpoint on the test split of inputs/k{K} (K from its config).

    Refused (check_net_on_store) when the store's test scenes are among the net's own or its windows span
    other times than the net's training windows. Writes out/net_k{K}.json (with the checkpoint path and
    sha256) and returns its content.
    """
    from occnet.learn.inputs import stack_inputs
    from occnet.learn.model import INFER_BATCH, predict
    model, cfg, dev = _load_net(checkpoint, device)
    k = int(cfg["frames"])
    path = result_path(out, "net", k)
    _check_free(path, overwrite)
    g, attrs, grid = open_store(store, k)
    if GridSpec.from_dict(cfg["grid"]) != grid:
        raise DataError(f"{checkpoint}: trained on grid {cfg['grid']}, but {store} has grid {attrs['grid']}")
    window = check_net_on_store(cfg, checkpoint, store, g, allow_window_mismatch)
    test_idx = split_indices(g, "test")
    if test_idx.size == 0:
        raise DataError(f"{store}: no test frames in frames/split")
    t0 = time.perf_counter()
    res = _header("net", "net", k, store_identity(store, g), len(test_idx))
    inputs = read_frames(g, f"inputs/k{k}", test_idx)
    t = time.perf_counter()
    pred = predict(model, stack_inputs(inputs, cfg["inputs"], grid), batch_size or INFER_BATCH)  # the net's channels, timed with it
    predict_s = time.perf_counter() - t
    if pred.shape != inputs.shape:
        raise DataError(f"{checkpoint}: predicts {pred.shape[1:]} grids, store {store} has {inputs.shape[1:]}")
    labels = read_frames(g, "labels", test_idx)
    channel = read_frames(g, "frames/channel", test_idx)
    res["checkpoint"] = {"path": str(Path(checkpoint).resolve()), "sha256": sha256_file(checkpoint),
                         "device": str(dev), "config": {k_: cfg.get(k_) for k_ in
                                                        ("frames", "inputs", "model", "loss", "epochs", "lr", "seed", "grid", "store")},
                         "window": window}
    res.update(score(pred, labels, channel, attrs.get("channels", RADAR_CHANNELS), grid))
    res.update(iou=res["metrics"]["iou"], miou=res["metrics"]["miou"])  # top-level copies for quick reading
    res["panels"] = panel_record(g, attrs, test_idx, pred)
    res["timing"] = {"predict_s": predict_s, "total_s": time.perf_counter() - t0,
                     "fps": len(test_idx) / max(predict_s, 1e-9)}
    write_json_atomic(path, res)
    return _clean(res)


def _same_store(a: dict, b: dict) -> bool:
    keys = ("path", "schema_version", "scenes", "frames", "grid", "n_frames", "content")
    return all(a.get(k) == b.get(k) for k in keys)


def _reuse_or_run(path: Path, ident: dict, run, overwrite: bool, sha: str | None = None) -> dict:
    """An existing result for the same store (and checkpoint) is reused; else run() computes it."""
    if path.exists() and not overwrite:
        old = json.loads(path.read_text())
        if not _same_store(old.get("store", {}), ident):
            raise DataError(f"{path}: result is from another store ({old.get('store', {}).get('path')}); pass --overwrite")
        if sha is not None and old.get("checkpoint", {}).get("sha256") != sha:
            raise DataError(f"{path}: result is from another checkpoint; pass --overwrite")
        return old
    return run()


def frames_sweep(store, frames: list[int], checkpoints: dict[int, Path] | None = None, out=Path("results"),
                 overwrite: bool = False, ism_k: int | None = None, allow_window_mismatch: bool = False) -> dict:
    """mIoU vs the number of aggregated sweeps K, as the paper's frames figure.

    For each k: ray trace (results/raytrace_k{k}.json) and the net where checkpoints has k
    (results/net_k{k}.json); existing result files of the same store (and checkpoint sha256)
    are reused, missing ones computed. The best classic ISM (max of Delta and Gaussian at
    ism_k, default 20 if the store has it, else its largest K) is a flat line. Writes
    results/frames_sweep.json and results/frames_curve.png (both regenerated every call).
    """
    out = Path(out)
    checkpoints = {int(k): Path(v) for k, v in (checkpoints or {}).items()}
    ks = sorted({int(k) for k in frames})
    if not ks:
        raise DataError("frames sweep: no K given")
    g, attrs, _ = open_store(store, ks[0])
    have = sorted(int(k) for k in attrs.get("frames", []))
    missing = [k for k in ks if k not in have]
    if missing:
        raise DataError(f"{store}: no inputs/k for K {missing}; the store has k in {have}")
    for k, c in checkpoints.items():
        if not c.is_file():
            raise DataError(f"{c}: checkpoint for k={k} not found")
        check_checkpoint(c)  # refused before the ray tracing, not after
    ident = store_identity(store, g)
    ism_k = int(ism_k) if ism_k is not None else (20 if 20 in have else have[-1])
    sweep = {"store": ident, "ks": ks, "raytrace": {}, "net": {}, "ism": None}
    for k in ks:
        r = _reuse_or_run(result_path(out, "raytrace", k), ident,
                          lambda: evaluate_baseline(store, "raytrace", k, out, overwrite=True), overwrite)
        sweep["raytrace"][k] = r["metrics"]["miou"]
        if k in checkpoints:
            sha = sha256_file(checkpoints[k])
            r = _reuse_or_run(result_path(out, "net", k), ident,
                              lambda: evaluate_checkpoint(store, checkpoints[k], out, overwrite=True,
                                                          allow_window_mismatch=allow_window_mismatch), overwrite, sha)
            if int(r["K"]) != k:
                raise DataError(f"{checkpoints[k]}: trained with K={r['K']}, given for k={k}")
            sweep["net"][k] = r["metrics"]["miou"]
    isms = {}
    for name in ISMS:
        r = _reuse_or_run(result_path(out, name, ism_k), ident,
                          lambda: evaluate_baseline(store, name, ism_k, out, overwrite=True), overwrite)
        isms[name] = r["metrics"]["miou"]
    best = max(isms, key=lambda n: isms[n] if isms[n] is not None else -1)
    sweep["ism"] = {"method": best, "K": ism_k, "miou": isms[best], "all": isms}
    ref_name = "net" if sweep["net"] and min(sweep["net"]) == ks[0] else "raytrace"
    sweep["reference"] = {"method": ref_name, "k": ks[0], "miou": sweep[ref_name][ks[0]]}
    sweep["figure"] = str(plot_frames_curve(sweep, out / "frames_curve.png"))
    write_json_atomic(out / "frames_sweep.json", sweep)
    return _clean(sweep)


def run_checkpoint(runs, k: int) -> Path:
    """The best checkpoint of the run at K: runs/k{K}/best.pt (occnet.learn.config.run_dir)."""
    return run_dir(k, runs) / "best.pt"


def model_names(baseline: str | None = None, models: str | None = None, checkpoint=None) -> list[str]:
    """What `occ eval` is asked to evaluate, in MODELS order: `baseline` (comma-separated delta,
    gaussian, raytrace, or all), `models` (MODELS names, or all) and the net if `checkpoint` is given."""
    names = []
    if baseline is not None:
        given = [m.strip() for m in str(baseline).split(",") if m.strip()]
        names += BASELINES if given == ["all"] else given
        if not given or any(n not in BASELINES for n in names):
            raise ConfigError(f"baseline {baseline!r}: expected comma-separated {', '.join(BASELINES)}, or all "
                              "(the net: --checkpoint)", param="baseline", value=baseline)
    if models is not None:
        names += parse_models(models)
    if checkpoint is not None:
        names.append("net")
    return [m for m in MODELS if m in names]


def run(store, models=(), frames=None, checkpoint=None, runs=Path("runs"), out=Path("results"),
        device: str = "auto", ism_params=None, overwrite: bool = False, allow_window_mismatch: bool = False) -> list[dict]:
    """What `occ eval` does. Each of `models` (MODELS names) at each K of `frames`: the baselines,
    and the net from `checkpoint` (one K only) or else runs/k{K}/best.pt. With no model and more
    than one K, the frames sweep (frames_sweep; nets from runs/k{K}/best.pt where they exist).
    frames None: the checkpoint's K with a checkpoint, else 20; a checkpoint of another K is refused.
    Every argument is checked before any work; returns the result records in that order."""
    models = list(models)
    given = frames is not None
    frames = sorted({int(k) for k in (frames if given else (20,))})
    bad = [m for m in models if m not in MODELS]
    if bad:
        raise ConfigError(f"models {','.join(models)}: expected {', '.join(MODELS)}", param="models")
    if not frames:
        raise ConfigError("frames: expected at least one K, e.g. 20 or 1,5,10,20", param="frames")
    if not models and len(frames) < 2:
        raise ConfigError("nothing to evaluate: pass --baseline, --models or --checkpoint, or a list "
                          "--frames 1,5,10,20 for the frames curve")
    if checkpoint is not None and "net" not in models:
        raise ConfigError(f"checkpoint {checkpoint}: --models has no net", param="checkpoint")
    if checkpoint is not None and len(frames) > 1:
        raise ConfigError(f"checkpoint {checkpoint}: one net has one K; pass one --frames, or leave --checkpoint out "
                          f"to take runs/k{{K}}/best.pt at each K", param="checkpoint")
    net_k = checkpoint_frames(checkpoint) if checkpoint is not None else None
    frames = frames if given or net_k is None else [net_k]
    if net_k is not None and frames != [net_k]:
        raise ConfigError(f"checkpoint {checkpoint}: trained with K={net_k}, not --frames {frames[0]}; pass "
                          f"--frames {net_k} or leave --frames out", param="checkpoint")
    nets = {}
    if "net" in models:
        # an explicit checkpoint was loaded and checked by checkpoint_frames above; runs/k{K}/best.pt is checked here
        nets = {k: Path(checkpoint) if checkpoint is not None else check_checkpoint(run_checkpoint(runs, k)) for k in frames}
    if not models:
        nets = {k: run_checkpoint(runs, k) for k in frames if run_checkpoint(runs, k).exists()}
    from occnet.learn.checkpoint import load_checkpoint
    for k, c in nets.items():  # a net on scenes it trained on, or on windows of another span: refused before any work
        g, _, _ = open_store(store, k)
        check_net_on_store(load_checkpoint(c).get("config") or {}, c, store, g, allow_window_mismatch)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # an unusable folder fails now, not after the evaluation
    if not models:
        return [frames_sweep(store, frames, nets, out=out, overwrite=overwrite, allow_window_mismatch=allow_window_mismatch)]
    done = []
    for k in frames:
        done += [evaluate_baseline(store, n, frames=k, out=out, overwrite=overwrite,
                                   ism_params=ism_params if n != "raytrace" else None) for n in models if n != "net"]
        if "net" in models:
            done.append(evaluate_checkpoint(store, nets[k], out=out, device=device, overwrite=overwrite,
                                            allow_window_mismatch=allow_window_mismatch))
    return done
