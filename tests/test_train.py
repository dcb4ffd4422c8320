import io
import json

import numpy as np
import pytest
import torch
import zarr
from rich.console import Console

from labelgen.fake_store import make_fake_store

from labelgen.common.errors import ConfigError
from labelgen.nuscenes_io import DataError
from occnet.learn import train as train_mod
from occnet.learn.data import FrameStream, class_counts, make_loader, split_indices
from occnet.learn.model import PRESETS, UNet, class_codes, coord_channels, load_model, predict
from occnet.learn.objective import COSINE_FLOOR, class_weights
from helpers import run_training

TINY = dict(width=4, depth=2, batch_size=8)


def quiet():
    return Console(file=io.StringIO(), width=120)


@pytest.fixture(scope="module")
def store(fake_store):
    # 4 chunks of 16 frames, scenes of 8: train/val/test all present
    return fake_store("store.zarr", n_frames=64, chunk=16)


@pytest.fixture(scope="module")
def repeat_store(fake_store):
    # 3 worlds repeated: val frames are copies of train frames
    return fake_store("store.zarr", n_frames=80, chunk=16, n_worlds=3)


def test_fake_store_follows_schema(store):
    g = zarr.open_group(str(store), mode="r")
    a = g.attrs.asdict()
    assert a["complete"] is True and a["frames"] == [1, 20] and a["schema_version"] == 2
    assert g["labels"].shape == (64, 215, 50) and g["inputs/k20"].dtype == np.uint8
    lab = g["labels"][:]
    assert set(np.unique(lab)) == {0, 1, 2, 255}
    off, age, xy = g["points/offsets"][:], g["points/age"][:], g["points/xy"][:]
    f = 5  # inputs/k{K} == rasterised points of age < K
    for k in (1, 20):
        raster = np.zeros((215, 50), np.uint8)
        s = slice(off[f], off[f + 1])
        r = np.floor(xy[s, 0] / 0.4).astype(int)
        c = np.floor((xy[s, 1] + 10) / 0.4).astype(int)
        m = age[s] < k
        raster[r[m], c[m]] = 1
        assert np.array_equal(raster, g[f"inputs/k{k}"][f])


def test_model_shapes_and_presets():
    for d in (1, 2, 3):
        assert UNet(width=4, depth=d)(torch.zeros(2, 1, 215, 50)).shape == (2, 3, 215, 50)
    assert UNet(in_channels=2, width=4, depth=2)(torch.zeros(1, 2, 37, 11)).shape == (1, 3, 37, 11)
    with torch.no_grad():
        assert UNet(**PRESETS["paper"]).eval()(torch.zeros(1, 1, 215, 50)).shape == (1, 3, 215, 50)


def test_class_codes_are_argmax_with_its_first_max_rule():
    z = torch.tensor([[[[0.0, 1.0, 2.0]], [[0.0, 1.0, 2.0]], [[0.0, 0.5, 2.0]]]])  # ties at every cell: the first largest wins
    assert class_codes(z).tolist() == [[[0, 0, 0]]]
    g = torch.Generator().manual_seed(0)
    z = torch.randint(0, 3, (4, 3, 40, 12), generator=g).float()[..., :37, :11]  # many ties, a strided view as the net's crop
    assert torch.equal(class_codes(z), z.argmax(1))


def test_coord_channels_and_coords_model():
    c = coord_channels(2, 4, 5)
    assert c.shape == (2, 2, 4, 5)
    assert torch.allclose(c[0, 0, :, 0], torch.tensor([0.125, 0.375, 0.625, 0.875]))  # row centres, range
    assert torch.allclose(c[1, 1, 0], torch.tensor([-0.8, -0.4, 0.0, 0.4, 0.8]))       # column centres, lateral
    m = UNet(width=4, depth=2, coords=True)
    assert m(torch.zeros(2, 1, 37, 11)).shape == (2, 3, 37, 11)
    assert m.down[0][0].in_channels == 3 and m.hparams()["coords"] is True
    assert "coords" not in UNet(width=4, depth=2).hparams()   # old checkpoints' model dicts still match


def test_cosine_schedule_and_coords_run(store, tmp_path):
    r = run_training(store, 20, tmp_path / "c", epochs=3, schedule="cosine", coords=True, lr=0.04, console=quiet(), **TINY)
    assert r["epochs_done"] == 3
    lrs = [json.loads(l)["lr"] for l in (tmp_path / "c/metrics.jsonl").read_text().splitlines()]
    lo = 0.04 * COSINE_FLOOR   # cosine from 0.04 to lo over T_max = 3 epochs
    want = [lo + (0.04 - lo) * (1 + np.cos(np.pi * e / 3)) / 2 for e in range(3)]
    assert np.allclose(lrs, want)
    model, cfg = load_model(tmp_path / "c/best.pt")
    assert model.coords and cfg["scheduler"]["type"].startswith("Cosine")
    with pytest.raises(ConfigError, match="^schedule step: unknown"):
        run_training(store, 20, tmp_path / "d", schedule="step", console=quiet(), **TINY)
    # resuming a cosine run needs its schedule: another --epochs or --schedule would bend it
    for kw in ({"epochs": 4, "schedule": "cosine"}, {"epochs": 3, "schedule": "plateau"}):
        with pytest.raises(DataError, match="scheduler"):
            run_training(store, 20, tmp_path / "c", resume=True, coords=True, lr=0.04, console=quiet(), **kw, **TINY)


def test_threads_and_channels_last_are_recorded_and_load_anywhere(store, tmp_path):
    torch.set_num_threads(2)  # not the run's 1 (conftest puts the session's count back after the test)
    r = run_training(store, 20, tmp_path / "cl", epochs=1, threads=1, channels_last=True, console=quiet(), **TINY)
    assert r["epochs_done"] == 1 and torch.get_num_threads() == 2  # the caller's thread count is kept
    cfg = json.loads((tmp_path / "cl/config.json").read_text())
    assert cfg["threads"] == 1 and cfg["channels_last"] is True
    model, _ = load_model(tmp_path / "cl/best.pt")  # an NCHW model from an NHWC run's weights
    ck = torch.load(tmp_path / "cl/best.pt", weights_only=False)
    ref = UNet(**ck["config"]["model"]).to(memory_format=torch.channels_last)
    ref.load_state_dict(ck["model"])
    x = torch.from_numpy(zarr.open_group(str(store), mode="r")["inputs/k20"][:4]).float().unsqueeze(1)
    with torch.no_grad():  # the same net in either layout, up to float rounding
        assert torch.allclose(model(x), ref.eval()(x), atol=1e-4, rtol=1e-4)
    default = json.loads(_default_config(store, tmp_path))
    assert "threads" not in default and "channels_last" not in default  # unset: config.json as before
    with pytest.raises(ConfigError, match="^threads 0: expected an integer >= 1"):
        run_training(store, 20, tmp_path / "t0", threads=0, console=quiet(), **TINY)


def _default_config(store, tmp_path) -> str:
    run_training(store, 20, tmp_path / "def", epochs=1, console=quiet(), **TINY)
    return (tmp_path / "def/config.json").read_text()


def _stream(store, **kw):
    ds = FrameStream(store, 20, "train", train=True, seed=3, **kw)
    ds.set_epoch(1)
    return [(x.numpy(), y.numpy()) for x, y in ds]


def test_stream_deterministic_shuffled_flipped_and_complete(store):
    a, b = _stream(store), _stream(store)
    assert all(np.array_equal(x1, x2) and np.array_equal(y1, y2) for (x1, y1), (x2, y2) in zip(a, b))
    g = zarr.open_group(str(store), mode="r")
    idx = split_indices(g, "train")
    lab, inp = g["labels"][:][idx], g["inputs/k20"][:][idx]
    # every train frame exactly once, each either as stored or mirrored (columns reversed)
    seen, flips = [], 0
    for x, y in a:
        hit = [i for i in range(len(idx)) if np.array_equal(inp[i], x) and np.array_equal(lab[i], y)]
        hit_f = [i for i in range(len(idx)) if np.array_equal(inp[i][:, ::-1], x) and np.array_equal(lab[i][:, ::-1], y)]
        assert len(hit + hit_f) >= 1
        seen.append((hit + hit_f)[0])
        flips += bool(hit_f) and not hit
    assert sorted(seen) == list(range(len(idx)))
    assert 0 < flips < len(idx)
    assert seen != sorted(seen)  # shuffled
    ds = FrameStream(store, 20, "train", train=True, seed=3)
    ds.set_epoch(2)
    assert any(not np.array_equal(x1, x2) for (x1, _), (x2, _) in zip(a, ds))  # other epoch, other order
    cached = _stream(store, cache=True)
    assert all(np.array_equal(x1, x2) and np.array_equal(y1, y2) for (x1, y1), (x2, y2) in zip(a, cached))


def test_val_stream_in_order_and_workers_cover_split(store):
    g = zarr.open_group(str(store), mode="r")
    idx = split_indices(g, "val")
    ds = FrameStream(store, 20, "val", train=False)
    ys = np.stack([y.numpy() for _, y in ds])
    assert np.array_equal(ys, g["labels"][:][idx])
    tr = FrameStream(store, 20, "train", train=True)
    n = sum(len(x) for x, _ in make_loader(tr, batch_size=4, workers=2))
    assert n == len(tr) == len(split_indices(g, "train"))


def test_class_weights_inverse_frequency(store):
    g = zarr.open_group(str(store), mode="r")
    idx = split_indices(g, "train")
    counts = class_counts(g, idx)
    lab = g["labels"][:][idx]
    assert counts.tolist() == [int((lab == c).sum()) for c in range(3)]
    w = class_weights(counts)
    assert np.allclose(np.array(w) * counts, counts.sum() / 3)
    assert class_weights([10, 0, 30])[1] == 0.0


def test_a_few_steps_lower_the_loss(store):
    torch.manual_seed(0)
    model = UNet(width=4, depth=2)
    opt = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9)
    x, y = next(iter(make_loader(FrameStream(store, 20, "train", train=True), batch_size=8)))
    x, y = x.float().unsqueeze(1), y.long()
    fn = train_mod.make_loss("lovasz", None, "cpu")
    losses = []
    for _ in range(15):
        loss = fn(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]  # 0.66 x here on 1 and 2 threads (0.66-0.69 x over seeds 0-2 on 1 thread)


@pytest.mark.slow
def test_overfits_repeated_frames(repeat_store, tmp_path):
    # depth 4: the free/unobserved call needs context far along range (depth 3 learns it slowly)
    r = run_training(repeat_store, 20, tmp_path / "run", epochs=10, width=4, depth=4, batch_size=4, console=quiet())
    # best of 10 epochs, the default preset at width 4: 1.00 here on 1 thread (0.93 at epoch 5, 1.00 from 6);
    # 0.8 leaves epochs of room for other CPUs and thread counts
    assert r["best_val_miou"] > 0.8, r
    lines = [json.loads(l) for l in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [l["epoch"] for l in lines] == list(range(1, 11))
    assert set(lines[0]) >= {"epoch", "train_loss", "val_iou", "val_miou", "lr", "samples_per_s", "seconds"}
    assert set(lines[0]["val_iou"]) == {"free", "occupied", "unobserved"}
    cfg = json.loads((tmp_path / "run/config.json").read_text())
    assert cfg["store_identity"]["scenes"] and cfg["grid"]["res"] == 0.4 and cfg["frames"] == 20
    model, mcfg = load_model(tmp_path / "run/best.pt", "cpu")
    g = zarr.open_group(str(repeat_store), mode="r")
    pred = predict(model, g["inputs/k20"][:5])
    assert pred.dtype == np.uint8 and pred.shape == (5, 215, 50) and set(np.unique(pred)) <= {0, 1, 2}
    # the default preset ('fast') at width 4, depth 4: its options in the record
    assert mcfg["model"] == {"in_channels": 1, "n_classes": 3, "width": 4, "depth": 4, "skip": "add",
                             "decoder_convs": 1, "separable_from": 0}


@pytest.mark.parametrize("loss", ["lovasz", "wce"])
def test_resume_equals_uninterrupted(store, tmp_path, loss):
    kw = dict(loss=loss, console=quiet(), **TINY)
    run_training(store, 20, tmp_path / "a", epochs=2, **kw)
    run_training(store, 20, tmp_path / "b", epochs=1, **kw)
    r = run_training(store, 20, tmp_path / "b", epochs=2, resume=True, **kw)
    assert r["epochs_done"] == 2
    a = torch.load(tmp_path / "a/last.pt", weights_only=False)
    b = torch.load(tmp_path / "b/last.pt", weights_only=False)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert a["scheduler"] == b["scheduler"]

    def strip(p):
        return [{k: v for k, v in json.loads(l).items() if k not in ("samples_per_s", "seconds")}
                for l in p.read_text().splitlines()]
    assert strip(tmp_path / "a/metrics.jsonl") == strip(tmp_path / "b/metrics.jsonl")


def test_ctrl_c_keeps_last_completed_epoch(store, tmp_path, monkeypatch):
    real = train_mod.evaluate
    calls = []

    def eval_then_interrupt(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)
    monkeypatch.setattr(train_mod, "evaluate", eval_then_interrupt)
    con = quiet()
    r = run_training(store, 20, tmp_path / "run", epochs=3, console=con, **TINY)
    assert r["interrupted"] and r["epochs_done"] == 1
    assert torch.load(tmp_path / "run/last.pt", weights_only=False)["epoch"] == 1
    assert "--resume" in con.file.getvalue()
    monkeypatch.setattr(train_mod, "evaluate", real)
    assert run_training(store, 20, tmp_path / "run", epochs=2, resume=True, console=quiet(), **TINY)["epochs_done"] == 2


def test_bad_inputs(store, tmp_path):
    q = dict(console=quiet(), **TINY)
    with pytest.raises(DataError, match="no such store; run occ build-dataset first"):
        run_training(tmp_path / "nope.zarr", 20, tmp_path / "o", **q)
    inc = make_fake_store(tmp_path / "inc.zarr", n_frames=40, frames=(20,), complete=False)
    with pytest.raises(DataError, match="unfinished"):
        run_training(inc, 20, tmp_path / "o", **q)
    with pytest.raises(DataError, match=r"no inputs/k5.*\[1, 20\]"):
        run_training(store, 5, tmp_path / "o", **q)
    only_train = make_fake_store(tmp_path / "tr.zarr", n_frames=16, frames=(20,))
    with pytest.raises(DataError, match="no val frames"):
        run_training(only_train, 20, tmp_path / "o", **q)
    with pytest.raises(DataError, match="nothing to resume"):
        run_training(store, 20, tmp_path / "o", resume=True, **q)
    with pytest.raises(ConfigError, match="^loss dice: unknown"):
        run_training(store, 20, tmp_path / "o", loss="dice", **q)
    stub = tmp_path / "stub"  # a run stopped in its first epoch leaves config.json alone: no run to keep
    stub.mkdir()
    (stub / "config.json").write_text("{}")
    with pytest.raises(DataError, match="no epoch finished.*without --resume"):
        run_training(store, 20, stub, resume=True, **q)
    run_training(store, 20, stub, epochs=1, **q)
    assert (stub / "last.pt").exists() and json.loads((stub / "config.json").read_text())["frames"] == 20
    with pytest.raises(ConfigError, match="--resume .* or --overwrite .*not both"):
        run_training(store, 20, stub, epochs=1, resume=True, overwrite=True, **q)
    run_training(store, 20, tmp_path / "o", epochs=1, **q)
    with pytest.raises(DataError, match="already holds a run"):
        run_training(store, 20, tmp_path / "o", epochs=1, **q)
    with pytest.raises(DataError, match="model"):
        run_training(store, 20, tmp_path / "o", epochs=2, resume=True, console=quiet(), width=8, depth=2)
    with pytest.raises(DataError, match="frames"):
        run_training(store, 1, tmp_path / "o", epochs=2, resume=True, **q)
    # another objective or stream than the epochs before is another run, not this one resumed
    for kw, flag in (({"loss": "ce"}, "--loss"), ({"seed": 7}, "--seed"), ({"lr": 0.01}, "--lr")):
        with pytest.raises(DataError, match=f"checkpoint {next(iter(kw))} .* same {flag}"):
            run_training(store, 20, tmp_path / "o", epochs=2, resume=True, **kw, **q)
    # a bad option is refused before --overwrite removes the run it would replace
    kept = {f: (tmp_path / "o" / f).read_bytes() for f in ("best.pt", "last.pt", "metrics.jsonl")}
    for kw, name in (({"epochs": 0}, "epochs"), ({"batch_size": 0}, "batch_size"), ({"lr": -1.0}, "lr"),
                     ({"width": 0}, "width"), ({"loader_workers": -1}, "loader_workers"), ({"device": "gpu"}, "device")):
        with pytest.raises(ConfigError, match=f"^{name} "):
            run_training(store, 20, tmp_path / "o", overwrite=True, **{**q, **kw})
    assert kept == {f: (tmp_path / "o" / f).read_bytes() for f in kept}
    assert run_training(store, 20, tmp_path / "o", epochs=1, overwrite=True, **q)["epochs_done"] == 1


def test_train_config_round_trips_config_json(store, tmp_path):
    from occnet.learn.config import TrainConfig
    run_training(store, 20, tmp_path / "run", epochs=1, loss="wce", console=quiet(), **TINY)
    text = (tmp_path / "run/config.json").read_text()
    cfg = TrainConfig.from_dict(json.loads(text))
    assert json.dumps(cfg.to_dict(), indent=2) + "\n" == text   # config.json is exactly TrainConfig
    assert cfg.loss == "wce" and len(cfg.class_weights) == 3 and cfg.batch_size == 8
    ck = torch.load(tmp_path / "run/last.pt", weights_only=False)
    assert TrainConfig.from_dict(ck["config"]) == cfg             # what resume reloads
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("class_weights", "class_weights_method")}
    old["store_identity"] = {k: cfg.store_identity[k] for k in ("scenes", "frames", "grid", "schema_version")}
    assert TrainConfig.from_dict(old).class_weights is None       # a file of an earlier version loads


def test_train_step_is_the_plain_sgd_step_on_cpu(store):
    x, y = next(iter(make_loader(FrameStream(store, 20, "train", train=True), batch_size=8)))
    fn = train_mod.make_loss("lovasz+ce", None, "cpu")
    torch.manual_seed(0)
    a = UNet(width=4, depth=2)
    b = UNet(width=4, depth=2)
    b.load_state_dict(a.state_dict())
    opt_a, opt_b = train_mod.make_optimizer(a, 0.05), train_mod.make_optimizer(b, 0.05)
    scaler = train_mod.make_scaler(torch.device("cpu"))
    assert not scaler.is_enabled()
    for _ in range(2):
        la = train_mod.train_step(a, (x, y), fn, opt_a, scaler)
        lb = fn(b(x.float().unsqueeze(1)), y.long())
        opt_b.zero_grad()
        lb.backward()
        opt_b.step()
        assert la == lb.item()
    assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.state_dict())


def test_a_resume_of_another_model_names_the_preset_that_rebuilds_it():
    from occnet.learn.model import PRESETS, UNet
    from occnet.learn.train import _model_hint
    assert _model_hint(UNet(**PRESETS["small"]).hparams()) == "resume with --preset small"
    assert _model_hint(UNet(width=4, depth=2).hparams()) == "resume with --preset small --width 4 --depth 2"
    assert _model_hint(UNet(coords=True).hparams()) == "resume with --preset small --coords"
    assert _model_hint(UNet(**PRESETS["fast"]).hparams()) == "resume with --preset fast"
    # a depth-4 net separable from level 2: no preset builds it
    old = UNet(width=8, depth=4, skip="add", decoder_convs=1, separable_from=2).hparams()
    assert _model_hint(old) == "no preset builds that model, so this run cannot be resumed"
