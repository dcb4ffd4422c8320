"""The store's frames streamed to torch for training: a chunk-aware shuffled frame stream (opening and
validating a store, its splits and reads: occnet.learn.store_frames, which this module re-exports).

Frames are read a whole zarr chunk (along the frame axis) at a time: an epoch visits the
chunks holding frames of the split in a seeded random order, `buffer_chunks` chunks are pooled
and their frames shuffled, then yielded. DataLoader workers take disjoint chunks
(chunk i -> worker i % n_workers). Order and flips depend only on (seed, epoch, worker), so a
run is reproducible and a resumed run sees the same stream as an uninterrupted one.

Distributed training (rank r of world_size W): every rank builds the same shuffled stream and
keeps the frames at positions j with j % W == r (the stream cut to a multiple of W, so every
rank makes the same number of steps). Consecutive runs of B/W frames on the W ranks together
are exactly the B consecutive frames a single process takes as one batch. This costs every
rank a read of every chunk of the split (the frames of a shuffled pool come from all its
chunks). Evaluation (train=False) needs no such match: ranks take disjoint chunks.
"""
from __future__ import annotations

import numba
import numpy as np
import torch
import zarr
from torch.utils.data import IterableDataset, get_worker_info

from labelgen.common.errors import DataError
from labelgen.store import read_array
from occnet.learn.augment import AUG_KEYS, RNG_TAGS
from occnet.learn.augment import apply as apply_augmentations
from occnet.learn.config import HFLIP_P
from occnet.learn.inputs import DEFAULT_INPUTS, check_inputs, stack_inputs
from occnet.learn.store_frames import (_chunk_groups, class_counts, decode_codes, encode_codes, frame_runs,  # noqa: F401
                                       open_store, read_frames, split_indices, store_identity)


class FrameStream(IterableDataset):
    """Yields (input uint8 (H, W), label uint8 (H, W)) tensors of one split of the store; with inputs
    other than "radar" (occnet.learn.inputs) the input is the net's (C, H, W), its extra channels made
    from the frame's radar grid after the flip and the augmentations.

    train=True: chunks in seeded random order, frames shuffled within a pool of `buffer_chunks`
    chunks, horizontal flip (columns, y -> -y) with p=0.5. train=False: store order, no flip.
    augment: config.json's `augment` dict; its keys beyond hflip_p (occnet.learn.augment.AUG_KEYS:
    cluster dropout, clutter, pose jitter) act on train=True pools after the flip, each with its
    own generator seeded (seed, epoch, worker, tag), so the shuffle and flips stay those of a
    stream without them.
    cache=True reads the split into memory once, up front, instead of chunk by chunk per epoch.
    Call set_epoch(e) before iterating an epoch. rank / world_size: this process's share under
    distributed training (see the module docstring); len() stays the split's frame count.
    """

    def __init__(self, store, frames: int, split: str, train: bool, seed: int = 0,
                 buffer_chunks: int = 4, cache: bool = False, rank: int = 0, world_size: int = 1,
                 augment: dict | None = None, inputs: str = DEFAULT_INPUTS):
        if not 0 <= rank < world_size:
            raise ValueError(f"FrameStream: rank {rank} outside world_size {world_size}")
        self.rank, self.world_size = rank, world_size
        g, _, self.grid = open_store(store, frames)
        self.aug = {k: float(v) for k, v in (augment or {}).items() if k in AUG_KEYS and v}
        self.hflip_p = float((augment or {}).get("hflip_p", HFLIP_P))
        self.store, self.key = str(store), f"inputs/k{frames}"
        self.inputs = check_inputs(inputs)
        self.idx = split_indices(g, split)
        self.chunk = g[self.key].chunks[0]
        if g["labels"].chunks[0] != self.chunk:
            raise DataError(f"{store}: labels and {self.key} are chunked differently along frames")
        self.groups = list(_chunk_groups(self.idx, self.chunk))
        self.train, self.seed, self.buffer_chunks, self.cache = train, seed, buffer_chunks, cache
        self.epoch = 0
        self._mem, self._g = None, None
        if cache:  # before any worker forks, so workers share the pages
            self._fill_cache()

    def __len__(self) -> int:
        return len(self.idx)

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    def _read(self, gi: int):
        """(inputs, labels) uint8 (n, H, W) of chunk group gi, from memory or one chunk read each."""
        c, rows = self.groups[gi]
        if self._mem is not None:
            s = self._mem_off[gi]
            return self._mem[0][s:s + len(rows)], self._mem[1][s:s + len(rows)]
        sl = slice(c * self.chunk, (c + 1) * self.chunk)
        try:
            if self._g is None:
                self._g = zarr.open_group(self.store, mode="r")
            return read_array(self._g, self.key, sl)[rows], read_array(self._g, "labels", sl)[rows]
        except (FileNotFoundError, KeyError) as e:  # the store went away under a running job
            raise DataError(f"{self.store}: frames {sl.start + rows[0]}-{sl.start + rows[-1]} of {self.key} / labels "
                            f"cannot be read any more ({type(e).__name__}: {e}); was the store moved, deleted or "
                            f"rebuilt during the run?") from None

    def _fill_cache(self):
        parts = [self._read(i) for i in range(len(self.groups))]
        self._mem_off = np.cumsum([0] + [len(r) for _, r in self.groups])
        self._mem = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
        self._g = None

    def __iter__(self):
        self._g = None  # a fresh handle per process (workers get a pickled copy)
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        rng = np.random.default_rng([self.seed, self.epoch, wid])
        aug_rngs = {t: np.random.default_rng([self.seed, self.epoch, wid, n]) for t, n in RNG_TAGS.items()}
        order = rng.permutation(len(self.groups)) if self.train else np.arange(len(self.groups))
        mine = order[order % nw == wid] if nw > 1 else order  # a fixed chunk -> worker map
        W, r = self.world_size, self.rank
        if W > 1 and not self.train:  # evaluation: disjoint chunks per rank
            mine, W, r = mine[r::W], 1, 0
        # train under W ranks: the stream's frame positions j < keep with j % W == r
        keep = sum(len(self.groups[int(i)][1]) for i in mine) // W * W
        j = 0
        step = self.buffer_chunks if self.train else 1
        for s in range(0, len(mine), step):
            parts = [self._read(int(i)) for i in mine[s:s + step]]
            x = np.concatenate([p[0] for p in parts])
            y = np.concatenate([p[1] for p in parts])
            if self.train:
                perm = rng.permutation(len(x))
                x, y = x[perm], y[perm]
                flip = rng.random(len(x)) < self.hflip_p
                x[flip], y[flip] = x[flip, :, ::-1], y[flip, :, ::-1]  # columns = y; mirror y -> -y
                if self.aug:
                    x, y = apply_augmentations(x, y, self.aug, self.grid, aug_rngs)
            if self.inputs != DEFAULT_INPUTS:
                x = stack_inputs(x, self.inputs, self.grid)
            pos = np.arange(j, j + len(x))
            j += len(x)
            for i in np.flatnonzero((pos % W == r) & (pos < keep)) if W > 1 else range(len(x)):
                yield torch.from_numpy(np.ascontiguousarray(x[i])), torch.from_numpy(np.ascontiguousarray(y[i]))


def worker_init(_):
    """DataLoader workers decode chunks; one torch (and ray-tracing numba) thread each so they do not fight the model."""
    torch.set_num_threads(1)
    numba.set_num_threads(1)


def make_loader(ds: FrameStream, batch_size: int, workers: int = 0, pin: bool = False):
    """The stream's DataLoader. Workers that ray-trace a second input channel (numba's parallel kernels) are
    spawned, not forked: the trainer has started numba's OpenMP pool, and GNU OpenMP aborts a forked child
    that uses it ("fork() called from a process already using GNU OpenMP")."""
    spawn = workers > 0 and ds.inputs != DEFAULT_INPUTS
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, num_workers=workers, pin_memory=pin,
                                       worker_init_fn=worker_init if workers else None,
                                       persistent_workers=False, multiprocessing_context="spawn" if spawn else None)
