"""Static int8 variants of one net side by side, all measured in one run: onnxruntime's QDQ and
QOperator formats with per-channel or per-tensor weight scales (MinMax activation ranges), and QDQ
per-channel with Percentile and Entropy ranges; each variant's net-alone frames/s on one core, synthetic test mIoU and, with --real, the
real store's per-frame mIoU of the net given for it (make real's keyframe net, K = 3), beside float32.

    taskset -c 0 python -m bench.int8 --store STORE --checkpoint runs/k20/best.pt \\
        [--real data/real.zarr --real-checkpoint runs-kf/k3/best.pt --real-store data/synth-kf.zarr]

Activation ranges come from up to CALIB_FRAMES train frames of each net's training store (the
keyframe net's from --real-store, its synthetic keyframe store), never a test split or a real frame.
Speed: the first --speed-frames test frames of --store, ORT_BATCH frames per run, best of --rounds
interleaved rounds. mIoU: argmax, confusion summed over every test frame (occnet.deploy.export.onnx_miou).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core for everything

import argparse
import contextlib
import io
import itertools
import sys
import tempfile
import time
from pathlib import Path

# every format x weight scale with MinMax ranges, then the other range methods on QDQ per-channel weights
# (`occ export --quantize int8` writes QDQ per-tensor MinMax, the second variant)
VARIANTS = [dict(quant_format=f, per_channel=pc, calibration_method="minmax")
            for f, pc in itertools.product(("qdq", "qoperator"), (True, False))] + \
           [dict(quant_format="qdq", per_channel=True, calibration_method=m) for m in ("percentile", "entropy")]


def _label(v: dict) -> str:
    return f"{v['quant_format']:<9} {'per-channel' if v['per_channel'] else 'per-tensor':<11} {v['calibration_method']}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True, help="the synthetic store --checkpoint was trained on")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--real", type=Path, help="a real store: every frame a test frame")
    ap.add_argument("--real-checkpoint", type=Path, help="the net for --real")
    ap.add_argument("--real-store", type=Path, help="the synthetic store --real-checkpoint was trained on (its calibration frames)")
    ap.add_argument("--speed-frames", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from bench.presets import speeds
    from occnet.deploy.export import CALIB_FRAMES, onnx_bytes, onnx_miou, quantize_int8, verification_inputs
    from occnet.deploy.backends import ORT_BATCH, OnnxBackend, TorchBackend

    def calib(tb, store):
        return verification_inputs(store, tb.frames, tb.grid, split="train", max_frames=CALIB_FRAMES, fallback=False)

    rows = {}
    with tempfile.TemporaryDirectory(prefix="occ-bench-int8-") as d:
        tmp = Path(d)
        tb = TorchBackend(a.checkpoint, device="cpu", threads=1)
        blob = onnx_bytes(tb)
        (tmp / "f32.onnx").write_bytes(blob)
        cx = calib(tb, a.store)
        xt, lt = verification_inputs(a.store, tb.frames, tb.grid, max_frames=None, labels=True)
        real = None
        if a.real and a.real_checkpoint:
            rtb = TorchBackend(a.real_checkpoint, device="cpu", threads=1)
            rblob = onnx_bytes(rtb)
            (tmp / "real-f32.onnx").write_bytes(rblob)
            rcx = calib(rtb, a.real_store or rtb.net_cfg.get("store"))
            xr, lr = verification_inputs(a.real, rtb.frames, rtb.grid, max_frames=None, labels=True)
            real = (rblob, rcx, xr, lr, rtb.frames)
        backends = {"float32": OnnxBackend(tmp / "f32.onnx", threads=1)}
        rows["float32"] = {"test": onnx_miou(backends["float32"], xt, lt)}
        if real:
            rows["float32"]["real"] = onnx_miou(OnnxBackend(tmp / "real-f32.onnx", threads=1), real[2], real[3])
        for i, v in enumerate(VARIANTS):
            name = _label(v)
            t0 = time.perf_counter()
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # the histogram calibrators' progress lines
                    (tmp / f"q{i}.onnx").write_bytes(quantize_int8(blob, cx, **v))
            except Exception as e:  # a variant onnxruntime cannot build is reported, not fatal
                rows[name] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:80]}"}
                continue
            backends[name] = OnnxBackend(tmp / f"q{i}.onnx", threads=1)
            rows[name] = {"test": onnx_miou(backends[name], xt, lt)}
            if real:
                with contextlib.redirect_stdout(io.StringIO()):
                    (tmp / f"rq{i}.onnx").write_bytes(quantize_int8(real[0], real[1], **v))
                rows[name]["real"] = onnx_miou(OnnxBackend(tmp / f"rq{i}.onnx", threads=1), real[2], real[3])
            print(f"{name}: quantised and scored in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        fps = speeds(backends, xt[:a.speed_frames], a.rounds)
    base = rows["float32"]
    print(f"store {a.store} ({len(xt)} test frames, K={tb.frames}); calibration {len(cx)} train frames; speed on "
          f"{min(len(xt), a.speed_frames)} test frames, {ORT_BATCH} frames per run, best of {a.rounds} interleaved "
          f"rounds, 1 thread" + (f"; real {a.real} ({len(real[2])} frames, K={real[4]}), calibration "
                                 f"{len(real[1])} train frames of the keyframe net's store" if real else ""))
    print(f"\n{'variant':<33} {'fr/s':>7} {'x f32':>6} {'test mIoU':>10} {'change':>8} {'real mIoU':>10} {'change':>8}")
    for name, r in rows.items():
        if "error" in r:
            print(f"{name:<33} {r['error']}")
            continue
        rl = r.get("real")
        print(f"{name:<33} {fps[name]:7.1f} {fps[name] / fps['float32']:6.2f} {r['test']:10.4f} "
              f"{r['test'] - base['test']:+8.4f} " + (f"{rl:10.4f} {rl - base['real']:+8.4f}" if rl is not None else ""))


if __name__ == "__main__":
    main()
