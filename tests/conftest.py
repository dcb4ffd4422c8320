"""Fixtures shared by the test files. pytest puts this folder on sys.path (rootdir-relative
imports, no package), so test files import helpers.py (shared helpers) and realdata by name.

Process-global state the tests share is pinned, so that no test's result depends on what ran before it:

- torch's intra-op thread count is 1 for the whole session (module fixtures included) and put
  back after every test that changes it: float rounding follows the thread count, and tiny nets
  gain nothing from threads on a busy machine.
- numba's omp threading layer, when it starts (the first parallel call in the process), sets the
  calling thread's OpenMP thread count, which is torch's, to NUMBA_NUM_THREADS. It is started here,
  before any test, so that no test's first numba call can change torch's thread count after it.
- The global RNGs (torch, numpy, random), which occnet.learn.train seeds, are put back after every test.
- A test that uses the real scene (it, a fixture it requests, or a helper of its module names
  realdata.REAL) is marked `real` at collection, and skipped, saying where the scene was looked
  for, when ../shared/nuscenes-real is not there.
- os.environ is put back after every test: a dask LocalCluster sets OMP_NUM_THREADS, MKL_NUM_THREADS,
  OPENBLAS_NUM_THREADS, MALLOC_TRIM_THRESHOLD_ and PYTHONHASHSEED in the parent process
  (distributed.nanny.pre-spawn-environ) and leaves them, so every later subprocess would inherit them.
"""
from __future__ import annotations

import ast
import inspect
import os
import random
import re

import numba
import numpy as np
import pytest
import torch

from labelgen.fake_store import make_fake_store
from realdata import REAL

numba.get_num_threads()  # starts numba's threading layer now, before torch's thread count is set


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def global_state_kept():
    threads = torch.get_num_threads()
    rng = torch.get_rng_state(), np.random.get_state(), random.getstate()
    env = dict(os.environ)
    yield
    if dict(os.environ) != env:
        os.environ.clear()
        os.environ.update(env)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    torch.set_rng_state(rng[0])
    np.random.set_state(rng[1])
    random.setstate(rng[2])


@pytest.fixture(scope="session")
def fake_store(tmp_path_factory):
    """fake_store(name="fake.zarr", **kw): a new fake store (labelgen.fake_store.make_fake_store's
    arguments) in a fresh temporary folder; session-scoped, so module fixtures can build on it."""
    def make(name: str = "fake.zarr", **kw):
        return make_fake_store(tmp_path_factory.mktemp("fake") / name, **kw)
    return make


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The environment of a CLI subprocess: one OpenMP thread, unbuffered output, a numba cache."""
    return {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR") or str(tmp_path_factory.mktemp("numba")),
            "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _source(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _real_names(module) -> set[str]:
    """REAL, and the module's own functions and module-level constants that reach it (helpers calling
    helpers included, e.g. FILES = _files(...) where _files reads REAL)."""
    names, funcs = {"REAL"}, {n: _source(f) for n, f in vars(module).items()
                              if inspect.isfunction(f) and f.__module__ == module.__name__}
    try:
        tree = ast.parse(_source(module))
    except SyntaxError:
        tree = ast.Module(body=[], type_ignores=[])
    for node in tree.body:
        if isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    funcs.setdefault(t.id, ast.unparse(node.value))
    while True:
        pattern = re.compile(r"\b(" + "|".join(map(re.escape, names)) + r")\b")
        more = {n for n, src in funcs.items() if n not in names and pattern.search(src)}
        if not more:
            return names
        names |= more


def pytest_collection_modifyitems(config, items):
    missing = not REAL.is_dir()
    skip = pytest.mark.skip(reason=f"the real nuScenes scene is not at {REAL} (set OCC_NUSCENES_REAL)")
    patterns = {}
    for item in items:
        module = getattr(item, "module", None)
        if module is None:
            continue
        if module not in patterns:
            patterns[module] = re.compile(r"\b(" + "|".join(map(re.escape, _real_names(module))) + r")\b")
        info = getattr(item, "_fixtureinfo", None)
        funcs = [item.function] + ([fd.func for defs in info.name2fixturedefs.values() for fd in defs] if info else [])
        if item.get_closest_marker("real") or any(patterns[module].search(_source(f)) for f in funcs):
            item.add_marker(pytest.mark.real)
            if missing:
                item.add_marker(skip)
