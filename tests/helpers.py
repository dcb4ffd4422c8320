"""Helpers several test files share (pytest puts tests/ on the path, so they `from helpers import ...`):
the small grid and net of the CLI tests, running `occ` as a user would, the one-line error checks,
a tiny checkpoint for a store, lock holders and planted temporaries, and a hard-linked dataroot copy."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from labelgen.grid import GridSpec

REPO = Path(__file__).resolve().parent.parent
SMALL = GridSpec(x_max=25.6, y_min=-3.2, y_max=3.2, res=0.4)  # 64 x 16 cells: an epoch in about a second
NET = ["--frames", "20", "--width", "4", "--depth", "2", "--device", "cpu", "--batch-size", "2"]
HOLD = ("import sys, time\nfrom labelgen.common.locks import output_lock\n"
        "with output_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(120)\n")


# ---------------------------------------------------------------- the CLI as a user runs it

def sigint_default():  # a shell's background job ignores SIGINT; the CLI must see it as a user would
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def occ(env, *args, timeout=120) -> subprocess.CompletedProcess:
    """`occ args` in a subprocess with environment `env`."""
    return subprocess.run([sys.executable, "-m", "cli", *map(str, args)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=sigint_default)


def user_error(res: subprocess.CompletedProcess, *names, strict: bool = True) -> str:
    """Exit 2, no traceback, one `error:` line, last on stderr, naming every one of `names`.
    strict: it is the only non-empty stderr line (the command failed before doing any work)."""
    assert res.returncode == 2, (res.returncode, res.stderr[-3000:])
    assert "Traceback" not in res.stderr + res.stdout, res.stderr[-3000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:"), res.stderr[-3000:]
    assert sum(ln.startswith("error:") for ln in lines) == 1, res.stderr
    if strict:
        assert len(lines) == 1, res.stderr
    for n in names:
        assert str(n) in lines[-1], (str(n), lines[-1])
    return lines[-1]


def cli_train(*args):
    """`occ train args` in this process (typer's CliRunner)."""
    from typer.testing import CliRunner
    import cli
    return CliRunner().invoke(cli.app, ["train", *map(str, args)])


def one_line(res, *names) -> str:
    """user_error for a CliRunner result."""
    assert res.exit_code == 2, (res.exit_code, res.stderr[-2000:], res.exception)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("error:") and sum(ln.startswith("error:") for ln in lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for n in names:
        assert str(n) in lines[-1], (n, lines[-1])
    return lines[-1]


def leftovers(folder: Path) -> list[str]:
    """Temporary files that could be taken for results."""
    return sorted(str(p) for p in Path(folder).rglob("*") if ".tmp" in p.name)


# ---------------------------------------------------------------- data

def save_checkpoint(path: Path, store: Path, frames: int = 3, seed: int = 0, inputs: str | None = None,
                    in_channels: int | None = None) -> Path:
    """A tiny untrained checkpoint (width 2, depth 2) for `store`'s grid at K = frames; inputs (None: no
    `inputs` key, as checkpoints before it) and in_channels (None: the channels of inputs) as given."""
    import torch
    from labelgen.store import open_store
    from occnet.learn.checkpoint import save_checkpoint as save
    from occnet.learn.model import UNet
    from occnet.learn.inputs import channel_count
    torch.manual_seed(seed)
    n_in = in_channels or channel_count(inputs or "radar")
    net = UNet(n_in, 3, width=2, depth=2)
    a = open_store(store).attrs.asdict()
    cfg = {"frames": frames, "grid": a["grid"], "model": net.hparams(), "in_channels": n_in, "store": str(store),
           "store_identity": {"scenes": a["scenes"], "frames": a["frames"], "grid": a["grid"], "build": a.get("build")}}
    if inputs is not None:
        cfg["inputs"] = inputs
    return save({"model": net.state_dict(), "config": cfg}, path)


def clone(src: Path, dst: Path, link=os.link) -> Path:
    """dst: a copy of the folder src, real folders, every file a hard link (or what `link` makes, e.g.
    os.symlink); edit a file by replacing it, never in place."""
    for d, _, files in os.walk(src):
        rel = Path(d).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            link(Path(d) / f, dst / rel / f)
    return dst


# ---------------------------------------------------------------- locks and temporaries

def holder(env, path: Path) -> subprocess.Popen:
    """A process that holds the output lock of `path` until stopped."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    p.wait()


def plant_temporaries(folder: Path, name: str, live: int, dead: int) -> dict:
    """Temporaries of `name` by a dead and a live writer, one of another output, and a plain file."""
    made = {"dead": folder / f".{name}.tmp-{dead}-0123abcd", "live": folder / f".{name}.tmp-{live}-89abcdef",
            "other": folder / f".other{name}.tmp-{dead}-00000000", "plain": folder / f"{name}.notes"}
    for k, p in made.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        if k == "dead":
            p.mkdir()
            (p / "half").write_bytes(b"x" * 100)
        else:
            p.write_bytes(b"keep")
    return made


# ---------------------------------------------------------------- training in the library

def run_training(store, frames: int = 20, out=Path("runs/k20"), *, resume: bool = False, overwrite: bool = False,
                 console=None, ddp: bool = False, **options) -> dict:
    """What `occ train` does: occnet.learn.train.train of train_config(store, frames, **options)."""
    from occnet.learn.train import train
    from occnet.learn.train_config import train_config
    return train(train_config(store, frames, **options), out, resume=resume, overwrite=overwrite, console=console,
                 ddp=ddp)
