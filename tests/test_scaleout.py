"""Scale-out: the dataset build on a dask.distributed cluster, and training with DDP (torchrun, gloo).

Dask tests use real LocalClusters of 2 worker processes on a tiny synthetic dataroot and compare
the store with a single-process build, file by file and array by array. DDP tests launch
`torchrun --nproc_per_node 2 -m cli train --ddp` on the fake store and compare the result with a
single-process run of the same global batch.
"""
import io
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from rich.console import Console


from labelgen.build import BuildConfig, build_dataset
from labelgen.common.errors import ConfigError, DataError
from labelgen.synth import write_synth
from occnet.learn.data import FrameStream, make_loader
from helpers import run_training

import distributed

ROOT = Path(__file__).resolve().parents[1]
VERSION = "v1.0-synth"
CFG = BuildConfig(frames=(1, 5))
SLOW_S = 1.5  # seconds the kill test adds to every scene on the workers, so a kill lands mid-scene


def quiet():
    return Console(file=io.StringIO(), width=120)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    return write_synth(tmp_path_factory.mktemp("synth") / "root", scenes=3, seed=0, duration=3.0)


@pytest.fixture(scope="module")
def reference(dataroot, tmp_path_factory):
    """The single-process build (workers=1, no scheduler) every dask build must equal."""
    out = tmp_path_factory.mktemp("ref") / "store.zarr"
    build_dataset(dataroot, VERSION, out, CFG, workers=1)
    return out


def _files(store: Path) -> dict:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


def assert_same_store(a: Path, b: Path):
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert ga.attrs.asdict() == gb.attrs.asdict()
    names = sorted(n for n, _ in ga.arrays()) + [f"{g}/{n}" for g, sub in ga.groups() for n, _ in sub.arrays()]
    assert names and sorted(n for n, _ in gb.arrays()) == sorted(n for n, _ in ga.arrays())
    for n in names:
        x, y = ga[n], gb[n]
        assert x.dtype == y.dtype and x.shape == y.shape and x.chunks == y.chunks, n
        assert np.array_equal(x[:], y[:]), n
    fa, fb = _files(a), _files(b)  # and byte-identical on disk (metadata and every chunk file)
    assert fa.keys() == fb.keys()
    assert [k for k in fa if fa[k] != fb[k]] == []


# ---------------------------------------------------------------- dask

def test_dask_local_cluster_store_equals_single_process(dataroot, reference, tmp_path, monkeypatch):
    import labelgen.build as build_module
    out = tmp_path / "dask.zarr"
    seen, via = [], []
    real = build_module.run_on_dask

    def spy(scheduler, jobs, *a, **kw):  # the scenes go through dask, not the local pool
        via.append((scheduler, len(jobs)))
        return real(scheduler, jobs, *a, **kw)
    monkeypatch.setattr(build_module, "run_on_dask", spy)
    s = build_dataset(dataroot, VERSION, out, CFG, workers=2, scheduler="dask",
                      on_scene=lambda name, res: seen.append((name, res)))
    assert via == [("dask", 3)]
    assert len(seen) == 3 and all(isinstance(res, int) for _, res in seen)
    assert s["frames"] == zarr.open_group(str(reference), mode="r")["labels"].shape[0] > 0
    assert_same_store(reference, out)
    assert not out.with_name(out.name + ".partial").exists()


class SlowScenes(distributed.WorkerPlugin):
    """On each worker (also one the nanny restarts): every scene sleeps SLOW_S before its work."""

    def setup(self, worker):
        import labelgen.build as build_module
        if getattr(build_module, "_slowed", False):
            return
        orig = build_module.process_scene

        def slow(scene, cfg):
            time.sleep(SLOW_S)
            return orig(scene, cfg)
        build_module.process_scene, build_module._slowed = slow, True


@pytest.mark.slow
def test_dask_worker_killed_mid_scene_build_completes(dataroot, reference, tmp_path):
    """Join a cluster by its tcp:// address; SIGKILL a worker process in the middle of a scene."""
    out = tmp_path / "killed.zarr"
    staging = out.with_name(out.name + ".partial") / "scenes"
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=logging.CRITICAL)
    client = distributed.Client(cluster)
    killed = {}

    def killer():
        t_end = time.time() + 120
        while time.time() < t_end and not list(staging.glob("*.npz")):  # the first scene is staged
            time.sleep(0.01)
        pids = client.run(os.getpid)
        for addr, keys in client.processing().items():
            # a worker in the middle of a scene whose staged file is not there yet
            busy = [k for k in keys if str(k).startswith("occ-stage-")
                    and not (staging / f"{str(k).split('-')[3]}.npz").exists()]
            if busy:
                killed.update(addr=addr, pid=pids[addr], key=str(busy[0]))
                os.kill(pids[addr], signal.SIGKILL)
                return

    try:
        client.register_plugin(SlowScenes())
        assert len(client.run(os.getpid)) == 2
        th = threading.Thread(target=killer, daemon=True)
        th.start()
        build_dataset(dataroot, VERSION, out, CFG, workers=2, scheduler=cluster.scheduler_address)
        th.join(5)
        assert killed, "no worker was busy with a scene when the first scene was staged"
        # the killed scene was started again on a live worker, and the store is the single-process one
        story = [t for t in cluster.scheduler.story(killed["key"]) if len(t) > 2 and t[2] == "processing"]
        assert len(story) >= 2, story
        assert_same_store(reference, out)
        client.wait_for_workers(2, timeout=30)
        assert killed["pid"] not in client.run(os.getpid).values()  # the nanny replaced the process
    finally:
        client.close()
        cluster.close()


def test_dask_bad_scheduler_address_is_one_line(dataroot, tmp_path):
    with pytest.raises(ConfigError, match="^scheduler 'localhost:1'") as e:
        build_dataset(dataroot, VERSION, tmp_path / "x.zarr", CFG, scheduler="localhost:1")
    assert e.value.param == "scheduler"


def test_default_build_does_not_import_dask(dataroot, tmp_path):
    code = ("import sys; from pathlib import Path; from labelgen.build import BuildConfig, build_dataset; "
            f"build_dataset(Path({str(dataroot)!r}), {VERSION!r}, Path({str(tmp_path / 'l.zarr')!r}), "
            "BuildConfig(frames=(1,)), scenes=1); "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')]")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)


# ---------------------------------------------------------------- DDP

TRAIN = dict(frames=20, epochs=2, batch_size=8, lr=0.05, loss="ce", width=4, depth=2, device="cpu", seed=0)


@pytest.fixture(scope="module")
def fake(fake_store):
    # 64 frames in chunks of 16; 48 train frames (6 global batches of 8), 8 val. Every frame has the
    # same ignore wedge, so CE's mean over valid cells is a mean over frames: per-rank halves average
    # to the global batch's loss exactly.
    return fake_store("store.zarr", n_frames=64, chunk=16)


@pytest.mark.parametrize("world,batch,workers", [(2, 8, 0), (3, 6, 0), (5, 5, 0), (2, 4, 2)])
def test_rank_streams_partition_each_global_batch(fake, world, batch, workers):
    """The W ranks' t-th batches of B/W together are the single process's t-th batch of B
    (also with DataLoader workers: each worker's stream is shared out the same way)."""
    def batches(rank, w, b):
        ds = FrameStream(fake, 20, "train", train=True, seed=1, rank=rank, world_size=w)
        ds.set_epoch(2)
        return [(x.numpy(), y.numpy()) for x, y in make_loader(ds, b, workers)]

    def frames(pairs):
        return sorted(a.tobytes() + c.tobytes() for x, y in pairs for a, c in zip(x, y))

    single = batches(0, 1, batch)
    per_rank = [batches(r, world, batch // world) for r in range(world)]
    steps = {len(p) for p in per_rank}
    assert len(steps) == 1  # every rank makes the same number of steps
    assert sum(len(x) for p in per_rank for x, _ in p) == 48 // world * world  # cut to a multiple of W
    for t in range(steps.pop()):
        assert frames(p[t] for p in per_rank) == frames([single[t]])
    val = [FrameStream(fake, 20, "val", train=False, rank=r, world_size=world) for r in range(world)]
    assert sum(len(list(v)) for v in val) == 8  # evaluation: every val frame on exactly one rank


def test_ddp_without_torchrun_is_one_line(fake, tmp_path, monkeypatch):
    for v in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(v, raising=False)
    with pytest.raises(DataError, match="torchrun"):
        run_training(fake, out=tmp_path / "r", ddp=True, console=quiet(), **TRAIN)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_processes_match_single_process(fake, tmp_path):
    one = run_training(fake, out=tmp_path / "one", console=quiet(), **TRAIN)
    flag = {"frames": "k"}  # run_training()'s parameter -> its CLI flag, where they differ
    args = [f"--{flag.get(k, k).replace('_', '-')}={v}" for k, v in TRAIN.items()]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
                        "-m", "cli", "train", "--ddp", "--store", str(fake), "--out", str(tmp_path / "ddp"), *args],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count('"epochs_done": 2') == 1  # rank 0 alone reports
    ddp_dir = tmp_path / "ddp"
    assert sorted(f.name for f in ddp_dir.iterdir()) == ["best.pt", "config.json", "last.pt", "metrics.jsonl"]
    cfg = json.loads((ddp_dir / "config.json").read_text())
    assert cfg["ddp"] == {"world_size": 2, "backend": "gloo", "batch_per_rank": 4} and cfg["batch_size"] == 8
    m1 = [json.loads(l) for l in (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()]
    m2 = [json.loads(l) for l in (ddp_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(m1) == len(m2) == 2
    for a, b in zip(m1, m2):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-4)
        assert b["val_miou"] == pytest.approx(a["val_miou"], abs=1e-3)  # from the summed confusion matrix
        assert b["val_iou"] == pytest.approx(a["val_iou"], abs=1e-3)
    w1 = torch.load(one["last_path"], weights_only=False)["model"]
    w2 = torch.load(ddp_dir / "last.pt", weights_only=False)["model"]
    assert w1.keys() == w2.keys()  # a plain UNet state_dict: load_model reads a DDP checkpoint as is
    # Tolerance: after 12 SGD steps two single-process runs that differ only in float summation order
    # (torch threads 1 vs 2) differ by up to ~5e-4 in a weight; per-rank (unsynchronised) BatchNorm
    # gives ~3e-2. 2e-3 admits the first and rejects the second.
    diff = max((w1[k].double() - w2[k].double()).abs().max().item() for k in w1)
    assert diff < 2e-3, diff
