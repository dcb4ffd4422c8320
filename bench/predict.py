"""Frames per second of the net on one CPU core, torch eager vs onnxruntime, net alone and end to end
(read radar, window, net, write the prediction store), each as a ratio to real time: five radars at
13 Hz are 65 frames/s. One run, one core (torch.set_num_threads(1), onnxruntime intra-op 1 thread,
numba 1 thread).

Default: a synthetic dataroot (`occ synth`, --scenes x --duration s) and the default U-Net
('small': width 8, depth 4) with random weights at K=--k (speed does not depend on the
weights); or --checkpoint a trained one.
"""
from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # before numba is imported: one core for everything
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REAL_TIME = 5 * 13.0  # frames/s: five radars at ~13 Hz


def make_checkpoint(path: Path, frames: int, width: int, depth: int) -> Path:
    import torch
    from labelgen.build import BuildConfig
    from labelgen.grid import DEFAULT_GRID
    from occnet.model import UNet
    torch.manual_seed(0)
    net = UNet(1, 3, width=width, depth=depth)
    cfg = {"frames": frames, "grid": DEFAULT_GRID.to_dict(), "model": net.hparams(), "in_channels": 1,
           "build": BuildConfig(frames=(frames,)).to_dict()}
    from occnet.checkpoint import save_checkpoint
    return save_checkpoint({"model": net.state_dict(), "config": cfg}, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None, help="a trained checkpoint (default: random default U-Net)")
    ap.add_argument("--k", dest="frames", metavar="K", type=int, default=20, help="K of the random net")
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--duration", type=float, default=8.0, help="s per synthetic scene")
    ap.add_argument("--batch-size", type=int, default=32)
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from labelgen.synth import write_synth
    from occnet.export import onnx_bytes
    from occnet.predict import OnnxBackend, TorchBackend, predict, scene_inputs
    from labelgen.nuscenes_io import NuScenesIndex
    tmp = Path(tempfile.mkdtemp(prefix="occ-bench-predict-"))
    root = write_synth(tmp / "root", scenes=a.scenes, seed=0, duration=a.duration)
    ck = a.checkpoint or make_checkpoint(tmp / "net.pt", a.frames, a.width, a.depth)
    # a store to verify the export on: the synthetic inputs themselves (no lidar needed for the check)
    tb = TorchBackend(ck, device="cpu", threads=1)
    index = NuScenesIndex(root, "v1.0-synth")
    x = scene_inputs(index.scene(index.scene_names[0]), tb.input_cfg)["inputs"]
    onnx_path = tmp / "net.onnx"
    onnx_path.write_bytes(onnx_bytes(tb))
    ob = OnnxBackend(onnx_path, threads=1)
    diff = max(float(np.abs(ob.probs(x[s:s + 32]) - tb.probs(x[s:s + 32])).max()) for s in range(0, len(x), 32))
    print(f"net {tb.net_cfg['model']}, K={tb.frames}, grid {tb.grid.shape}; {len(x)} frames of a {a.duration:.0f} s "
          f"synthetic scene; 1 thread; onnxruntime vs torch max abs prob diff {diff:.2e}")
    rows = []
    for name, be in (("torch eager", tb), ("onnxruntime", ob)):
        be.probs(x[:a.batch_size])  # warm-up
        t = time.perf_counter()
        for s in range(0, len(x), a.batch_size):
            be.probs(x[s:s + a.batch_size])
        rows.append((f"net only, {name}", len(x) / (time.perf_counter() - t)))
    # end to end: read radar, window, net, write; numba kernels are warmed up by the first run
    for name, kw in (("torch eager", {"checkpoint": ck}), ("onnxruntime", {"onnx": onnx_path})):
        predict(root, "v1.0-synth", tmp / "warm.zarr", overwrite=True, threads=1, device="cpu", **kw)
        t = time.perf_counter()
        s = predict(root, "v1.0-synth", tmp / "pred.zarr", overwrite=True, threads=1, device="cpu",
                    batch_size=a.batch_size, **kw)
        rows.append((f"end to end, {name}", s["frames"] / (time.perf_counter() - t)))
    t = time.perf_counter()
    n = 0
    for nm in index.scene_names:
        n += len(scene_inputs(index.scene(nm), tb.input_cfg)["inputs"])
    rows.append(("read radar + window only", n / (time.perf_counter() - t)))
    print(f"{'stage':<34} {'frames/s':>9} {'x real time (65 frames/s)':>26}")
    for name, fps in rows:
        print(f"{name:<34} {fps:9.1f} {fps / REAL_TIME:26.2f}")
    import shutil
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
