"""The U-Net presets side by side, all measured in one run: FLOPs per frame, net-alone frames/s on
one core with onnxruntime float32 and int8, synthetic test mIoU (float32 and int8), and with --real
the real store's per-frame test mIoU of the nets given for it (make real's keyframe nets, K = 3).

    taskset -c 0 python -m bench.presets --store STORE --checkpoint fast=runs/k20/best.pt \\
        --checkpoint small=runs-presets/small-k20/best.pt [--real data/real.zarr --real-checkpoint fast=runs-kf/k3/best.pt ...]

(`make presets` runs it on make all's and make real's nets.)

Without --checkpoint each preset is a random-weight net at K = 20 on a fake store (speed and FLOPs
only: no mIoU without trained weights). Speed: every net on the same --speed-frames input grids of
the store's test split, ORT_BATCH frames per run, best of --rounds interleaved rounds (each net once
per round, so a change of machine load hits all alike). int8: static QDQ (occnet.deploy.export.quantize_int8),
activation ranges from the net's own training store's train split, never a test split. mIoU: the
argmax of the probabilities, confusion summed over every test frame (occnet.deploy.export.onnx_miou).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core for everything

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _named(values: list[str], flag: str) -> dict[str, Path]:
    out = {}
    for v in values:
        name, sep, path = v.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"error: {flag} {v!r}: expected NAME=PATH")
        out[name] = Path(path)
    return out


def _onnx_pair(tb, calib: np.ndarray | None, tmp: Path, name: str):
    """(float32 OnnxBackend, int8 OnnxBackend or None) of a loaded TorchBackend."""
    from occnet.deploy.export import onnx_bytes, quantize_int8
    from occnet.deploy.backends import OnnxBackend
    blob = onnx_bytes(tb)
    (tmp / f"{name}.onnx").write_bytes(blob)
    ob = OnnxBackend(tmp / f"{name}.onnx", threads=1)
    if calib is None or len(calib) == 0:
        return ob, None
    (tmp / f"{name}-int8.onnx").write_bytes(quantize_int8(blob, calib))
    return ob, OnnxBackend(tmp / f"{name}-int8.onnx", threads=1)


def _calibration(tb, fallback_store) -> np.ndarray | None:
    """Up to CALIB_FRAMES train frames of the net's training store (fallback_store if it has none)."""
    from occnet.deploy.export import CALIB_FRAMES, verification_inputs
    for store in (tb.net_cfg.get("store"), fallback_store):
        if store and Path(store).exists():
            x = verification_inputs(store, tb.frames, tb.grid, split="train", max_frames=CALIB_FRAMES, fallback=False)
            if len(x):
                return x
    return None


def speeds(backends: dict, x: np.ndarray, rounds: int) -> dict:
    """name -> net-alone frames/s on x, best of `rounds` interleaved rounds."""
    from occnet.deploy.backends import ORT_BATCH
    best = {n: 0.0 for n in backends}
    for be in backends.values():
        be.probs(x[:ORT_BATCH])  # warm-up: onnxruntime allocates its arena on the first run
    for _ in range(rounds):
        for n, be in backends.items():
            t = time.perf_counter()
            for s in range(0, len(x), ORT_BATCH):
                be.probs(x[s:s + ORT_BATCH])
            best[n] = max(best[n], len(x) / (time.perf_counter() - t))
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="the synthetic store the nets were trained on (its test split)")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH", help="a trained net (repeat)")
    ap.add_argument("--real", type=Path, help="a real store (make real's data/real.zarr): every frame a test frame")
    ap.add_argument("--real-checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="a net for --real (make real's runs-kf/k3/best.pt), same NAME as its --checkpoint")
    ap.add_argument("--speed-frames", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from occnet.deploy.export import verification_inputs, onnx_miou
    from occnet.learn.model import PRESETS, UNet, flops_per_frame
    from occnet.deploy.backends import ORT_BATCH, TorchBackend
    cks = _named(a.checkpoint, "--checkpoint")
    real_cks = _named(a.real_checkpoint, "--real-checkpoint")
    with tempfile.TemporaryDirectory(prefix="occ-bench-presets-") as d:
        tmp = Path(d)
        store = a.store
        if not cks:  # random nets: speed and FLOPs only
            from bench.predict import make_checkpoint
            from labelgen.fake_store import make_fake_store
            store = store or make_fake_store(tmp / "fake.zarr", n_frames=128, frames=(20,))
            for name, hp in PRESETS.items():
                if name != "paper":  # 63x small's FLOPs: not a deployment candidate
                    cks[name] = make_checkpoint(tmp / f"{name}.pt", 20, **hp)
        rows, nets = {}, {}
        for name, ck in cks.items():
            tb = TorchBackend(ck, device="cpu", threads=1)
            ob, qb = _onnx_pair(tb, _calibration(tb, store), tmp, name)
            net = UNet(**tb.net_cfg["model"])
            rows[name] = {"model": tb.net_cfg["model"], "params": sum(p.numel() for p in net.parameters()),
                          "flops": flops_per_frame(net, tb.grid.shape), "trained": bool(a.checkpoint)}
            nets[name] = (tb, ob, qb)
        tb0 = next(iter(nets.values()))[0]
        x = verification_inputs(store, tb0.frames, tb0.grid, max_frames=a.speed_frames)
        backends = {(n, kind): be for n, (_, ob, qb) in nets.items() for kind, be in (("f32", ob), ("int8", qb)) if be}
        fps = speeds(backends, x, a.rounds)
        for n, (tb, ob, qb) in nets.items():
            rows[n]["fps"] = {kind: fps.get((n, kind)) for kind in ("f32", "int8")}
            if a.checkpoint:
                xt, lt = verification_inputs(store, tb.frames, tb.grid, max_frames=None, labels=True)
                rows[n]["n_test"] = len(xt)
                rows[n]["miou"] = {"f32": onnx_miou(ob, xt, lt), "int8": onnx_miou(qb, xt, lt) if qb else None}
            if n in real_cks:
                rtb = TorchBackend(real_cks[n], device="cpu", threads=1)
                rob, rqb = _onnx_pair(rtb, _calibration(rtb, None), tmp, f"real-{n}")
                xr, lr = verification_inputs(a.real, rtb.frames, rtb.grid, max_frames=None, labels=True)
                rows[n]["real"] = {"k": rtb.frames, "n": len(xr), "f32": onnx_miou(rob, xr, lr),
                                   "int8": onnx_miou(rqb, xr, lr) if rqb else None}
    base = rows[next(iter(rows))]
    print(f"store {store}; {len(x)} test frames for speed, {ORT_BATCH} frames per onnxruntime run, best of "
          f"{a.rounds} interleaved rounds, 1 thread; int8: static QDQ, per-tensor weights (occ export --quantize int8's), ranges from the train split")
    print(f"\n{'preset':<14} {'GFLOP/frame':>11} {'x first':>8} {'params':>8} {'f32 fr/s':>9} {'int8 fr/s':>10} "
          f"{'f32 GFLOP/s':>12} {'test mIoU f32':>14} {'int8':>7} {'real mIoU f32':>14} {'int8':>7}")
    f = lambda v, w, p=4: f"{v:{w}.{p}f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
    for n, r in rows.items():
        m, re = r.get("miou", {}), r.get("real", {})
        print(f"{n:<14} {r['flops'] / 1e9:11.4f} {r['flops'] / base['flops']:8.3f} {r['params']:8d} "
              f"{f(r['fps']['f32'], 9, 1)} {f(r['fps']['int8'], 10, 1)} {f(r['fps']['f32'] * r['flops'] / 1e9, 12, 1)} "
              f"{f(m.get('f32'), 14)} {f(m.get('int8'), 7)} {f(re.get('f32'), 14)} {f(re.get('int8'), 7)}")
    print("\nmodels: " + "; ".join(f"{n} {r['model']}" for n, r in rows.items()))
    if not a.checkpoint:
        print("random weights (no --checkpoint): FLOPs and speed only; mIoU needs trained nets")
    else:
        print(f"test mIoU on {next(iter(rows.values()))['n_test']} test frames of {store}"
              + "".join(f"; {n}: real K={r['real']['k']} on {r['real']['n']} frames of {a.real}" for n, r in rows.items() if "real" in r))
    print("\nratios (same run)")
    for n, r in rows.items():
        if r is not base:
            line = f"  {n} / {next(iter(rows))}: FLOPs {r['flops'] / base['flops']:.3f}, f32 frames/s {r['fps']['f32'] / base['fps']['f32']:.2f}"
            if r["fps"]["int8"] and base["fps"]["int8"]:
                line += f", int8 frames/s {r['fps']['int8'] / base['fps']['int8']:.2f}"
            if "miou" in r:
                line += f", test mIoU change {r['miou']['f32'] - base['miou']['f32']:+.4f}"
            print(line)


if __name__ == "__main__":
    main()
