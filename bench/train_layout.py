"""CPU training throughput by memory layout and by how the 2 cores are used, all in one run.

    .venv/bin/python -m bench.train_layout [--store data/store.zarr] [--frames 20] [--steps 12] [--rounds 2]

Configurations (each a train_step loop of the default net, lovasz+ce, batch 16, on the same
preloaded batches of the store's train split; a fake store when --store is not given):
  A  one process, torch's threads (all cores), NCHW (what `occ train` does today)
  B  one process, torch's threads, channels_last (NHWC) model and input
  C  two processes at once, one thread each, NCHW (two K's trained side by side)
  D  two processes at once, one thread each, channels_last
Samples/s is all processes' samples over the time to the last one's finish; the configurations alternate for
--rounds rounds (the machine is shared, so each is compared with its neighbours); the best round
of each is printed with its ratio to A. Nothing is asserted.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

import torch


def _worker(store, frames, steps, threads, channels_last, start, q):
    torch.set_num_threads(threads)
    from occnet.learn.data import FrameStream, make_loader
    from occnet.learn.config import DEFAULT_LR
    from occnet.learn.model import DEFAULT_PRESET, PRESETS, UNet
    from occnet.learn.objective import make_loss, make_optimizer, make_scaler
    from occnet.learn.train import train_step
    torch.manual_seed(0)
    model = UNet(**PRESETS[DEFAULT_PRESET]).train()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt, scaler = make_optimizer(model, DEFAULT_LR), make_scaler(torch.device("cpu"))
    loss = make_loss("lovasz+ce", None, "cpu")
    ds = FrameStream(store, frames, "train", train=True, seed=0)
    batches = []
    for x, y in make_loader(ds, 16, 0):
        if channels_last:
            x = x.unsqueeze(1).contiguous(memory_format=torch.channels_last).squeeze(1)
        batches.append((x, y))
        if len(batches) == steps + 1:
            break
    train_step(model, batches[0], loss, opt, scaler)  # warm-up
    start.wait()
    t0 = time.perf_counter()
    n = 0
    for b in batches[1:]:
        train_step(model, b, loss, opt, scaler)
        n += len(b[0])
    q.put((n, time.perf_counter() - t0))


def rate(store, frames, steps, procs, threads, channels_last) -> float:
    ctx = mp.get_context("spawn")
    start, q = ctx.Barrier(procs), ctx.Queue()
    ps = [ctx.Process(target=_worker, args=(store, frames, steps, threads, channels_last, start, q)) for _ in range(procs)]
    for p in ps:
        p.start()
    res = [q.get() for _ in ps]
    for p in ps:
        p.join()
    # all samples over the time to the last finish from the shared start (the barrier): a sum of each process's
    # own rate would count the one that finished first as running on after it stopped
    return sum(n for n, _ in res) / max(dt for _, dt in res)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path)
    ap.add_argument("--frames", dest="frames", metavar="K", type=int, default=20)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    n_cores = torch.get_num_threads()
    configs = {"A": (1, n_cores, False), "B": (1, n_cores, True), "C": (2, 1, False), "D": (2, 1, True)}
    with tempfile.TemporaryDirectory() as tmp:
        store = a.store
        if store is None:
            from labelgen.fake_store import make_fake_store
            store = make_fake_store(Path(tmp) / "store.zarr", n_frames=640, frames=(1, a.frames))
        print(f"store {store}  K={a.frames}  {a.steps} steps of batch 16 per process  torch threads {n_cores}  "
              f"load average {os.getloadavg()[0]:.2f}")
        best = {k: 0.0 for k in configs}
        for r in range(a.rounds):
            line = []
            for k, (procs, threads, cl) in configs.items():
                v = rate(store, a.frames, a.steps, procs, threads, cl)
                best[k] = max(best[k], v)
                line.append(f"{k} {v:.1f}")
            print(f"round {r + 1}: " + "  ".join(line) + f" samples/s  (load average {os.getloadavg()[0]:.2f})")
        for k, (procs, threads, cl) in configs.items():
            print(f"{k}: {procs} process(es) x {threads} thread(s), {'channels_last' if cl else 'NCHW'}: "
                  f"{best[k]:.1f} samples/s, ratio to A {best[k] / best['A']:.2f}")


if __name__ == "__main__":
    main()
