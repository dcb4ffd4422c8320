"""The net's input channels (occnet.learn.inputs): the visibility channel is the ray-trace baseline's
free corridor, a radar+visibility run records its inputs and every reader of the checkpoint follows
them, and a checkpoint whose inputs this code cannot make is refused in one line."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from helpers import SMALL, one_line, run_training, save_checkpoint
from rich.console import Console
from typer.testing import CliRunner

import cli
from labelgen.common.errors import ConfigError, StoreError
from labelgen.grid import FREE, GridSpec
from labelgen.raytrace import free_corridor
from occnet.eval.baselines import raytrace_baseline
from occnet.learn.data import FrameStream
from occnet.learn.inputs import stack_inputs

TINY = dict(width=4, depth=2, batch_size=8, epochs=1)
GRID = GridSpec(x_max=20.0, y_min=-4.0, y_max=4.0, res=0.4)  # 50 x 20 cells, the radar at cell (0, 10)


def test_one_cluster_straight_ahead_gives_the_ray_corridor_up_to_it():
    x = np.zeros((1,) + GRID.shape, np.uint8)
    x[0, 25, 10] = 1  # x 10.0-10.4 m, y 0-0.4 m: straight ahead of the radar
    v = stack_inputs(x, "radar+visibility", GRID)
    assert v.shape == (1, 2) + GRID.shape and v.dtype == np.uint8
    assert np.array_equal(v[0, 0], x[0])  # channel 0: the radar grid itself
    c = v[0, 1]
    assert c[:25, 10].all() and c[:25, 9].all()  # the corridor up to the cluster
    assert c[25, 10] == 0  # the cluster is no free cell
    assert not c[26:, 10].any()  # its shadow, to the grid's far edge
    assert c[49, 0] == 1 and c[49, 19] == 1  # rays that meet no cluster see to the edge
    # exactly the ray-trace baseline's free cells (the same call, labelgen.raytrace.raytrace_inputs)
    assert np.array_equal(c, (raytrace_baseline(x, GRID)[0] == FREE).astype(np.uint8))
    assert np.array_equal(stack_inputs(x, "radar", GRID), x[:, None])
    assert stack_inputs(x[:0], "radar+visibility", GRID).shape == (0, 2) + GRID.shape
    with pytest.raises(ConfigError, match=r"^inputs 'radar\+doppler': expected radar or radar\+visibility$"):
        stack_inputs(x, "radar+doppler", GRID)


@pytest.fixture(scope="module")
def store(fake_store):
    return fake_store("store.zarr", n_frames=48, chunk=16, grid=SMALL)


def test_stream_yields_the_corridor_of_the_augmented_frame(store):
    ds = FrameStream(store, 20, "train", train=True, seed=1, inputs="radar+visibility",
                     augment={"hflip_p": 0.5, "dropout_p": 0.3, "clutter": 2.0})
    x = np.stack([a.numpy() for a, _ in ds])
    assert x.shape[1:] == (2,) + SMALL.shape and x[:, 0].any()
    assert np.array_equal(x[:, 1], free_corridor(x[:, 0], SMALL))


def test_radar_visibility_run_records_its_inputs_and_is_followed(store, tmp_path):
    from occnet.deploy.backends import TorchBackend
    from occnet.eval.evaluate import evaluate_checkpoint
    from occnet.learn.calibration import calibrate
    run_training(store, 20, tmp_path / "vis", inputs="radar+visibility", console=Console(file=io.StringIO()), **TINY)
    cfg = json.loads((tmp_path / "vis/config.json").read_text())
    assert cfg["inputs"] == "radar+visibility" and cfg["in_channels"] == 2 and cfg["model"]["in_channels"] == 2
    ck = tmp_path / "vis/best.pt"
    calibrate(ck, store, max_frames=8)  # fits on its 2-channel val inputs
    tb = TorchBackend(ck, device="cpu")
    assert tb.inputs == "radar+visibility" and tb.model.in_channels == 2
    g_x = np.asarray(__import__("zarr").open_group(str(store), mode="r")["inputs/k20"][:4])
    with torch.no_grad():  # probs makes the corridor from the radar grids it is given
        z = tb.model(torch.from_numpy(stack_inputs(g_x, "radar+visibility", SMALL)).float()) / tb.temperature
    assert np.allclose(tb.probs(g_x), torch.softmax(z, 1).numpy(), atol=1e-6)
    r = evaluate_checkpoint(store, ck, tmp_path / "results", device="cpu")
    assert r["checkpoint"]["config"]["inputs"] == "radar+visibility" and 0 <= r["miou"] <= 1



def test_radar_visibility_trains_on_loader_workers(store, tmp_path):
    # the workers ray-trace the corridor with numba's parallel kernels after the trainer started numba's
    # OpenMP pool: forked, GNU OpenMP aborted them ("DataLoader worker exited unexpectedly"); spawned they run
    import numba
    numba.get_num_threads()
    out = tmp_path / "w"
    run_training(store, 20, out, inputs="radar+visibility", loader_workers=2, console=Console(file=io.StringIO()),
                 **TINY)
    assert (out / "best.pt").exists() and len((out / "metrics.jsonl").read_text().splitlines()) == 1

def test_export_takes_two_channels(store, tmp_path):
    pytest.importorskip("onnxruntime")
    from occnet.deploy.backends import OnnxBackend, TorchBackend
    from occnet.deploy.export import export_onnx
    ck = save_checkpoint(tmp_path / "v.pt", store, frames=20, inputs="radar+visibility")
    export_onnx(ck, tmp_path / "v.onnx", store=store, max_frames=8)
    ob = OnnxBackend(tmp_path / "v.onnx")
    assert ob.inputs == "radar+visibility" and ob.session.get_inputs()[0].shape[1] == 2
    x = np.asarray(__import__("zarr").open_group(str(store), mode="r")["inputs/k20"][:6])
    assert np.abs(ob.probs(x) - TorchBackend(ck, device="cpu").probs(x)).max() < 1e-4


def test_checkpoint_without_inputs_is_radar_and_unknown_inputs_are_refused(store, tmp_path):
    from occnet.deploy.backends import TorchBackend
    old = save_checkpoint(tmp_path / "old.pt", store, frames=20)  # no `inputs` key: a radar-only net
    assert TorchBackend(old, device="cpu").inputs == "radar"
    bad = save_checkpoint(tmp_path / "bad.pt", store, frames=20, inputs="radar+doppler", in_channels=2)
    odd = save_checkpoint(tmp_path / "odd.pt", store, frames=20, inputs="radar+visibility", in_channels=1)
    with pytest.raises(StoreError, match="takes inputs 'radar[+]doppler', which this occ cannot make"):
        TorchBackend(bad, device="cpu")
    for ck, what in ((bad, "cannot make"), (odd, "1 input channels but says it takes inputs 'radar+visibility'")):
        res = CliRunner().invoke(cli.app, ["eval", "--store", str(store), "--models", "net", "--checkpoint", str(ck),
                                           "--out", str(tmp_path / "r"), "--device", "cpu"])
        one_line(res, ck, what)
        res = CliRunner().invoke(cli.app, ["predict", "--checkpoint", str(ck), "--out", str(tmp_path / "p.zarr"),
                                           "--device", "cpu"])
        one_line(res, ck, what)
    res = CliRunner().invoke(cli.app, ["train", "--store", str(store), "--inputs", "lidar", "--out", str(tmp_path / "t")])
    one_line(res, "--inputs", "lidar", "radar+visibility")
