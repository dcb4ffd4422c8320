"""`occ`: the command line. Parses flags, calls into labelgen / occnet, reports. Nothing else."""
from __future__ import annotations

import contextlib
import errno
import functools
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Optional

import typer
import typer.core
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

# The flag vocabulary: every flag of every command, each with one meaning wherever it appears
# (tests/test_vocabulary.py walks each command's --help against it). A new flag is added here first.
VOCABULARY: dict[str, str] = {
    # what a command reads and writes
    "--dataroot": "a nuScenes-format dataroot (input)",
    "--version": "the dataroot's version folder (v1.0-mini, v1.0-trainval, v1.0-synth)",
    "--store": "a dataset store written by build-dataset (verify: also a prediction store)",
    "--pred": "a prediction store written by predict",
    "--checkpoint": "a trained checkpoint, runs/NAME/best.pt",
    "--onnx": "a model written by export",
    "--runs": "the folder of run folders runs/k{K}",
    "--ism-params": "a results folder whose Delta / Gaussian ISM parameters are taken instead of a search on val",
    "--synth-results": "a results folder of the synthetic keyframe store, shown for context (and its chosen gate)",
    "--real": "a real nuScenes-format dataroot to compare with",
    "--out": "what the command writes: a file, a folder or a store",
    "--overwrite": "replace an existing --out",
    "--skip-existing": "do nothing if --out already holds this output",
    # K, frames, splits, scenes
    "--frames": "K, the radar sweeps aggregated per input (the paper's frames): one, or a comma-separated list 1,5,10,20 where the command takes several",
    "--n-frames": "how many target frames to show",
    "--max-frames": "at most this many frames",
    "--stride": "sweeps between target frames of one radar",
    "--sweeps": "all (every sweep) | keyframes (2 Hz only)",
    "--every": "every N-th frame",
    "--split": "a split name: train | val | test",
    "--split-by": "how build-dataset assigns scenes to splits: random | official | test",
    "--val-fraction": "share of scenes in val (random split)",
    "--test-fraction": "share of scenes in test (random split)",
    "--stratify": "random split within each scene stratum (location; synth: scene type)",
    "--scenes": "the scenes: a count N (synth: how many to write; otherwise the first N) or comma-separated names",
    "--scene": "one scene name",
    "--seed": "the seed of the command's randomness (same seed, same output)",
    # models
    "--models": "comma-separated delta, gaussian, raytrace, net, or all",
    "--baseline": "classic baselines, comma-separated: delta, gaussian, raytrace, or all",
    "--device": "the torch device: auto | cpu | cuda",
    "--batch-size": "frames per net call (train: per step)",
    # parallelism
    "--workers": "parallel processes (scenes at a time)",
    "--loader-workers": "DataLoader worker processes",
    "--scheduler": "dask (a LocalCluster of --workers) or tcp://host:8786",
    "--threads": "torch threads",
    "--ddp": "DistributedDataParallel under torchrun",
    # synth
    "--duration": "seconds per scene",
    "--stats": "print sensor statistics against --real",
    # build-dataset
    "--input-radars": "self (the target radar's sweeps) | all (all five radars)",
    "--dynamic-filter": "velocity | dynprop | both | none",
    "--max-speed": "m/s above which a cluster is dynamic",
    "--min-ego-travel": "m; scenes where the ego travels less are excluded",
    # train
    "--epochs": "training epochs",
    "--lr": "learning rate",
    "--loss": "lovasz | ce | wce | lovasz+ce",
    "--schedule": "plateau | cosine",
    "--width": "base channels of the U-Net",
    "--depth": "down-sampling levels of the U-Net",
    "--preset": "a named U-Net: fast (default) | small | paper",
    "--coords": "add range and lateral position input channels (CoordConv)",
    "--inputs": "the net's input channels: radar | radar+visibility (with the ray-traced free corridor)",
    "--cache": "hold the training split in memory",
    "--resume": "continue from last.pt in --out",
    "--channels-last": "NHWC memory format",
    "--init": "start from this checkpoint's weights",
    "--teacher": "knowledge distillation: a calibrated checkpoint whose probabilities are soft targets",
    "--distill-temperature": "knowledge distillation: the temperature T of the soft targets",
    "--distill-weight": "knowledge distillation: the weight of its KL term beside the loss",
    "--aug-dropout": "training augmentation: input cell dropout probability",
    "--aug-clutter": "training augmentation: spurious clusters per frame",
    "--aug-rotate": "training augmentation: rotation, degrees",
    "--aug-shift": "training augmentation: shift, metres",
    # predict
    "--calibration": "a calibration.json written by calibrate",
    "--allow-window-mismatch": "predict even when K sweeps span other durations than the net's training windows",
    # calibrate
    "--label": "the name of a report panel",
    # export
    "--quantize": "none | int8: the exported model's weights",
    # map
    "--res": "map cell size, m",
    "--fusion": "probabilistic | classes: how each frame enters the map",
    "--visibility": "gated | none: the net's free evidence only where a ray of the frame's radar reaches",
    "--gate-params": "a gate.json (or its folder) of occ map --choose-gate: the visibility gate chosen on val",
    "--choose-gate": "choose the visibility gate's operating point on --pred's val scenes, into --out/gate.json",
    "--export": "extra map formats: ros (map_server .pgm + .yaml)",
}

# Flags renamed to the one vocabulary (VOCABULARY above): command -> old spelling -> what to use now.
# An old spelling fails with one line naming the new one; "" is a positional argument that became a flag.
RENAMED: dict[str, dict[str, str]] = {
    "build-dataset": {"--split": "--split-by (how scenes are split)"},
    "train": {"--workers": "--loader-workers (DataLoader workers)"},
    "eval": {"--frames-sweep": "--frames (a list of K, e.g. 1,5,10,20)", "--results": "--out"},
    "report": {"--results": "--out (the results folder REPORT.md is written into)"},
    "report-real": {"--results": "--out (the results folder REPORT.md is written into)"},
    "map": {"--ism": "--models net,delta,gaussian,raytrace, or all", "--evaluate": "--store (the dataset store to score against)"},
    "predict": {"--scenes-of": "--store (the dataset store whose --split scenes to predict)"},
    "inspect": {"": "--store"},
    "verify": {"": "--store"},
    "dataroot-version": {"": "--dataroot"},
    "calibrate": {"--evaluate-on": "--store STORE --split SPLIT (report ECE on that split; nothing is fit)"},
}

# Spellings of an earlier release that still work and are not advertised: K was --k (one) and --ks (a list).
ALIASES: dict[str, str] = {"--k": "--frames", "--ks": "--frames"}


def _old_spelling(command: str, args: list[str]) -> str | None:
    """The line for the first old spelling among a command's arguments, or None."""
    renamed = RENAMED.get(command, {})
    if "" in renamed and args and not args[0].startswith("-"):
        return f"{command} {args[0]}: the path is a flag now; use {renamed['']} {args[0]}"
    for a in args:
        if a == "--":
            break
        name = a.split("=", 1)[0]
        if name in renamed:
            return f"{command} {name}: renamed; use {renamed[name]}"
    return None


def _with_aliases(args: list[str]) -> list[str]:
    """args with each ALIASES spelling (also as --k=V) replaced by its flag; nothing after `--`."""
    out = list(args)
    for i, a in enumerate(out):
        if a == "--":
            break
        name, eq, value = a.partition("=")
        if name in ALIASES:
            out[i] = ALIASES[name] + eq + value
    return out


class _Group(typer.core.TyperGroup):
    def resolve_command(self, ctx, args):
        name, cmd, rest = super().resolve_command(ctx, args)
        line = _old_spelling(name, rest) if name else None
        if line:
            _fail(line)
        if cmd is not None and any(o == "--frames" for p in cmd.params for o in p.opts):
            rest = _with_aliases(rest)
        return name, cmd, rest


def _usage_line(self, file=None) -> None:
    """click's usage error (a bad flag or value) as one line naming the command, the flag and the value given,
    in place of its usage block: a user's mistake is one line."""
    cmd = self.ctx.command_path if getattr(self, "ctx", None) is not None else "occ"
    msg = self.format_message().rstrip(".")
    param = getattr(self, "param", None)
    if param is not None and getattr(param, "opts", None):
        argv = sys.argv[1:]
        for i, a in enumerate(argv):
            name, eq, value = a.partition("=")
            if name in param.opts:
                given = value if eq else (argv[i + 1] if i + 1 < len(argv) else "")
                msg = f"{msg} (given {given!r})"
                break
    print(f"error: {cmd}: {msg}; see {cmd} --help", file=file or sys.stderr)


def _one_line_usage_errors() -> None:
    import click
    classes = {click.exceptions.UsageError}
    with contextlib.suppress(ImportError):  # typer vendors its own click and raises that one's errors
        from typer import _click as vendored
        classes.add(vendored.exceptions.UsageError)
    for c in classes:
        c.show = _usage_line


_one_line_usage_errors()
app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="occ: radar occupancy grids learned from lidar (Sless et al. 2019) on nuScenes-format data.\n\n"
                       "Typical run: occ synth; occ build-dataset --frames 20; occ train; "
                       "occ eval --baseline delta; occ report. Deployment: occ predict; occ map; occ render; "
                       "occ export. Every command: --help.")
console = Console(stderr=True, soft_wrap=True)  # a message stays one line, whatever the width
out_console = Console()

DEFAULT_SYNTH = Path("data/synth")
DEFAULT_STORE = Path("data/store.zarr")
SYNTH_VERSION = "v1.0-synth"


# errno values that mean "this path cannot be written/read as asked": a user's path problem, not a bug
_PATH_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EISDIR, errno.EEXIST,
                errno.ENOSPC, errno.EDQUOT, errno.ENAMETOOLONG}
_INTERRUPTED = "interrupted; finished work is kept, rerun the same command to resume"


def _path_error(e: OSError, command, kw: dict) -> str | None:
    """One line for an OSError about a path the user gave (or a default one) to `command` (called
    with `kw`), naming its flag; None if it is not one."""
    if e.errno not in _PATH_ERRNOS or not e.filename:
        return None
    f = Path(os.fsdecode(e.filename))
    blocker = next((p for p in (f, *f.parents) if p.exists() and not p.is_dir()), None)
    if e.errno in (errno.ENOTDIR, errno.EEXIST) and blocker is not None:
        why = f"{blocker} is a file, not a folder"
    elif e.errno == errno.EEXIST:
        return None  # mkdir of an existing folder: a bug, not the user's path
    else:
        why = (e.strerror or type(e).__name__).lower()
    from labelgen.common.atomic import temp_target
    fa, best = (temp_target(f) or f).absolute(), None  # a temporary is about the output it becomes
    for name, v in kw.items():  # the path parameter it is about: the nearest one
        if isinstance(v, Path):
            va = v.absolute()
            common = next((i for i, (x, y) in enumerate(zip(fa.parts, va.parts)) if x != y), min(len(fa.parts), len(va.parts)))
            if common >= len(va.parts) - 1 and (best is None or common > best[0]):  # f is v, in v, or beside v
                best = (common, f"{flag(name)} {v}".strip(), fa == va)
    if f != blocker and not (best and best[2]):
        why = f"cannot write {f}: {why}"
    if best:
        return f"{best[1]}: {why}"
    return why if f != blocker else f"{f}: {why}"


def flag(param: str) -> str:
    """The flag of a library parameter: the same name, spelled as a flag (loader_workers: --loader-workers)."""
    return "--" + param.replace("_", "-")


def cli_message(e) -> str:
    """An OccError's line as the command line says it: a message about a parameter begins with its
    name, spelled here as its flag; a library message names any other parameter as its flag already."""
    msg = str(e)
    if "\n" in msg:  # re-raised from a DataLoader worker: torch prepends the worker's traceback
        msg = msg.strip().splitlines()[-1].split(f"{type(e).__name__}: ", 1)[-1]
    p = getattr(e, "param", None)
    if p and (msg == p or msg.startswith((p + " ", p + ":"))):
        msg = flag(p) + msg[len(p):]
    return msg


def _fail(line: str):
    console.print(f"[red]error:[/red] {escape(line)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _quiet_interrupted_io() -> None:
    """An interrupted async Zarr read leaves a pending task and a never-awaited coroutine in Zarr's
    I/O loop; at exit Python reports them (asyncio's log, unraisable hook, a warning) after our line."""
    import logging
    import sys
    warnings.filterwarnings("ignore", message=r"coroutine .* was never awaited", category=RuntimeWarning)
    logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)
    sys.unraisablehook = lambda unraisable: None


class Terminated(KeyboardInterrupt):
    """SIGTERM (kill, timeout, a job scheduler's stop) taken as an interrupt: the same unwinding, so every
    temporary of an atomic write is removed and the line says what is kept."""


def _terminate_as_interrupt() -> None:
    """In the main thread of the command's process, while SIGTERM has its default action: raise Terminated
    on it. A forked worker that inherits the handler dies of the signal as before."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        return
    pid = os.getpid()

    def handler(signum, frame):
        if os.getpid() != pid:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        raise Terminated()
    signal.signal(signal.SIGTERM, handler)


def _stopped(e: KeyboardInterrupt, interrupted: str):
    """The interrupt's one line; exit 130 (Ctrl-C) or 143 (SIGTERM)."""
    _quiet_interrupted_io()
    console.print(f"[yellow]{escape(interrupted)}[/yellow]", highlight=False, soft_wrap=True)
    raise typer.Exit(143 if isinstance(e, Terminated) else 130)


def user_errors(fn=None, *, interrupted: str = _INTERRUPTED):
    """Turn a user's mistake (an OccError, an unusable path, a damaged store) into one line on
    stderr and exit code 2; an interrupt into one line and exit code 130 (SIGTERM: 143)."""
    if fn is None:
        return functools.partial(user_errors, interrupted=interrupted)

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from labelgen.common.errors import OccError
        _terminate_as_interrupt()
        try:
            return fn(*a, **kw)
        except OccError as e:
            _fail(cli_message(e))
        except OSError as e:
            line = _path_error(e, wrapper, kw)
            if line is None:
                raise
            _fail(line)
        except KeyboardInterrupt as e:
            _stopped(e, interrupted)
        except SystemError as e:  # an interrupt raised inside a numba call: Python wraps it in SystemErrors
            cause = e
            while cause is not None and not isinstance(cause, KeyboardInterrupt):
                cause = cause.__cause__ or cause.__context__
            if cause is None:
                raise
            _stopped(cause, interrupted)
    return wrapper


@contextlib.contextmanager
def _bar(prog):
    """Stop a progress bar at the end; after an error or interrupt it leaves nothing behind
    (on a file or pipe nothing was drawn), so the message is the one line that is left."""
    try:
        yield prog
    except BaseException:
        if prog.live.is_started:
            prog.live.transient = True
            prog.live.stop()  # not prog.stop(): on a pipe that adds an empty line
        raise
    else:
        if prog.live.is_started:
            prog.stop()


def _progress():
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False)


def _parse_ints(flag: str, text: str, positive: bool = True) -> list[int]:
    """Comma-separated integers -> sorted distinct list; `positive`: also refuse < 1 (where no library checks)."""
    from labelgen.common.errors import ConfigError
    try:
        vals = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{flag} {text!r}: expected comma-separated positive integers, e.g. 1,5,10,20") from None
    if positive and (not vals or any(v < 1 for v in vals)):
        raise ConfigError(f"{flag} {text!r}: expected positive integers, e.g. 1,5,10,20")
    return sorted(set(vals))


# ---------------------------------------------------------------- synth

@app.command()
@user_errors(interrupted="interrupted; --out was not written (its temporary folder is removed), rerun the command")
def synth(out: Path = typer.Option(DEFAULT_SYNTH, help="Folder for the synthetic dataroot."),
          scenes: int = typer.Option(24, help="Number of scenes, each of --duration seconds."),
          seed: int = typer.Option(0, help="World seed; same seed, same bytes."),
          version: str = typer.Option(SYNTH_VERSION, help="Version folder name (what --version reads)."),
          duration: float = typer.Option(20.0, help="Seconds per scene (nuScenes: 20)."),
          workers: int = typer.Option(1, help="Scenes simulated in parallel processes (same bytes for any number)."),
          overwrite: bool = typer.Option(False, help="Replace an existing --out."),
          skip_existing: bool = typer.Option(False, help="Do nothing if --out already holds a dataroot of this version."),
          stats: bool = typer.Option(False, help="Print sensor statistics against the real dataroot --real."),
          real: Optional[Path] = typer.Option(None, help="With --stats: the real nuScenes-format dataroot to compare with.")):
    """Write a synthetic nuScenes-format dataroot from a procedural street world (lidar 20 Hz, 5 radars ~13 Hz)."""
    from labelgen import synth as synth_world
    from labelgen.common.errors import ConfigError
    if stats and real is None:  # checked before the simulation, not after it
        raise ConfigError("--stats: pass --real DATAROOT, the real dataroot to compare with")
    if stats and not Path(real).is_dir():
        raise ConfigError(f"--real {real}: no such folder (expected a nuScenes-format dataroot to compare with)")
    t0 = time.time()
    prog = _progress()
    task = prog.add_task("synth scenes", total=scenes, info="")

    def progress(done, total):  # the bar appears once write_synth has checked its arguments
        if not prog.live.is_started:
            prog.start()
        prog.update(task, completed=done, info="")
    with _bar(prog):
        wrote = synth_world.write_synth(out, scenes=scenes, seed=seed, version=version, duration=duration,
                                        overwrite=overwrite, progress=progress, workers=workers,
                                        skip_existing=skip_existing)
    if wrote is None:
        console.print(f"{out}: synthetic dataroot exists, kept (use --overwrite to regenerate)")
    else:
        console.print(f"wrote {out} ({scenes} scenes, version {version}) in {time.time() - t0:.1f} s")
    if stats:
        rows = synth_world.compare_dataroots(out, version, real)
        t = Table("quantity", "synth", "real", "ratio", title=f"synthetic vs {real}")
        for q, a, b, r in rows:
            t.add_row(q, f"{a:.3g}", f"{b:.3g}", f"{r:.2f}")
        out_console.print(t)


# ---------------------------------------------------------------- dataset

def _print_summary(s: dict):
    t = Table("", "frames", title=f"{s['path']}: {s['frames']} frames, {s['scenes']} scenes, "
                                  f"{s['size_bytes'] / 1e6:.1f} MB")
    for k, v in s["per_split"].items():
        strata = s.get("split_strata", {}).get(k)
        t.add_row(f"split {k}", f"{v} ({s['split_scenes'].get(k, 0)} scenes"
                  + (": " + ", ".join(f"{n} {c}" for c, n in strata.items()) if strata else "") + ")")
    for k, v in s["per_channel"].items():
        t.add_row(k, str(v))
    out_console.print(t)
    out_console.print("class fractions: " + ", ".join(f"{k} {v:.3f}" for k, v in s["class_fraction"].items()))
    out_console.print("input density (occupied input cells): " + ", ".join(f"k{k} {v:.4f}" for k, v in s["input_density"].items()))
    if s["excluded"]:
        for name, why in s["excluded"].items():
            out_console.print(f"excluded {name}: {why}")


@app.command("build-dataset")
@user_errors(interrupted="interrupted; finished scenes are kept in --out's .partial folder, rerun the same command to resume")
def build_dataset(dataroot: Path = typer.Option(DEFAULT_SYNTH, help="nuScenes-format dataroot."),
                  version: str = typer.Option(SYNTH_VERSION, help="Version folder, e.g. v1.0-trainval, v1.0-mini."),
                  out: Path = typer.Option(DEFAULT_STORE, help="The Zarr store to write."),
                  frames: str = typer.Option("20", help="K, the radar sweeps aggregated per input (the paper's frames), one or more: 1,5,10,20."),
                  stride: int = typer.Option(0, help="Sweeps between target frames; 0: the largest K, windows that do not overlap.", show_default=False),
                  scenes: Optional[str] = typer.Option(None, help="A count N (the first N) or comma-separated scene names."),
                  input_radars: str = typer.Option("self", help="self: the target radar's sweeps (paper); all: all five radars."),
                  sweeps: str = typer.Option("all", help="all: every sweep (radar ~13 Hz, lidar 20 Hz); keyframes: keyframes only (2 Hz), as a dataroot without sweeps/ — K then counts keyframes."),
                  dynamic_filter: str = typer.Option("velocity", help="velocity | dynprop | both | none."),
                  max_speed: float = typer.Option(1.0, help="m/s; clusters with faster compensated velocity are dynamic."),
                  split_by: str = typer.Option("random", help="How scenes are split: random (seeded by scene, --val-fraction / --test-fraction) | official | test (all frames test)."),
                  val_fraction: float = typer.Option(0.05, help="Share of scenes in val (random split; paper 0.05)."),
                  test_fraction: float = typer.Option(0.15, help="Share of scenes in test (random split; paper 0.15)."),
                  stratify: bool = typer.Option(True, "--stratify/--no-stratify", help="Random split: draw val and test within each stratum (the log's location; on occ synth's world also the scene type), each its share of their scenes; official: its val, drawn from the train scenes."),
                  seed: int = typer.Option(0, help="Split seed."),
                  min_ego_travel: float = typer.Option(5.0, help="m; scenes where the ego travels less are excluded."),
                  workers: int = typer.Option(1, help="Scenes processed in parallel processes."),
                  scheduler: Optional[str] = typer.Option(None, help="dask (a LocalCluster of --workers) or tcp://host:8786 (an existing dask cluster)."),
                  overwrite: bool = typer.Option(False, help="Replace an existing store / unfinished build.")):
    """Build the chunked Zarr store: lidar ground truth + radar inputs for every target radar sweep."""
    from labelgen.build import BuildConfig, build_dataset as run
    from labelgen.scenes import parse_scenes
    from labelgen.radar_input import RadarParams
    frames = _parse_ints("--frames", frames, positive=False)  # the build checks the values
    sel = parse_scenes(scenes)
    radar = RadarParams(dynamic_filter=dynamic_filter, max_speed=max_speed)
    cfg = BuildConfig(frames=tuple(frames), stride=stride, input_radars=input_radars, sweeps=sweeps, split_by=split_by, seed=seed,
                      stratify=stratify, val_fraction=val_fraction, test_fraction=test_fraction, min_ego_travel=min_ego_travel, radar=radar)
    prog = _progress()
    task = prog.add_task("scenes", total=None, info="")
    state = {"frames": 0}

    def start(total, done):  # the bar appears only once the inputs have been checked
        prog.start()
        prog.update(task, total=total, completed=done, info=f"{done} resumed" if done else "")

    def scene_done(name, res):
        if isinstance(res, int):
            state["frames"] += res
        prog.update(task, advance=1, info=f"{name}: {res if isinstance(res, str) else str(res) + ' frames'}; "
                                          f"{state['frames']} frames")
    with _bar(prog):
        s = run(dataroot, version, out, cfg, scenes=sel, workers=workers, overwrite=overwrite,
                on_scene=scene_done, on_start=start, scheduler=scheduler)
    _print_summary(s)
    console.print(f"built {out} in {s['seconds']:.1f} s")


@app.command("dataroot-version")
@user_errors(interrupted="interrupted")
def dataroot_version(dataroot: Path = typer.Option(..., help="A nuScenes-format dataroot.")):
    """Print the dataroot's version folder (v1.0-mini, v1.0-trainval, ...): the one holding the tables."""
    from labelgen.nuscenes_io import find_version
    out_console.print(find_version(dataroot))


@app.command()
@user_errors(interrupted="interrupted")
def inspect(store: Path = typer.Option(DEFAULT_STORE, help="A store written by build-dataset.")):
    """Print the summary of an existing store: frames per split and channel, class fractions, size."""
    from labelgen.build import summarize
    _print_summary(summarize(store))


@app.command()
@user_errors(interrupted="interrupted; nothing was written")
def verify(store: Path = typer.Option(DEFAULT_STORE, help="A store written by build-dataset, or a prediction store written by predict.")):
    """Read every chunk of a store and check its checksum and the manifest: exit 0 if sound, 1 naming each damaged chunk."""
    from occnet.deploy.pred_store import verify_any
    prog = _progress()
    task = prog.add_task("chunks", total=None, info="")

    def progress(done, total):
        if not prog.live.is_started:
            prog.start()
        prog.update(task, total=total, completed=done)
    with _bar(prog):
        r, rebuild = verify_any(store, progress=progress)
    for line in r["problems"]:
        console.print(f"[red]damaged:[/red] {escape(line)}", highlight=False, soft_wrap=True)
    if r["problems"]:
        n = len(r["problems"])
        console.print(f"{store}: {n} problem{'s' if n > 1 else ''}, {r['damaged_chunks']} of {r['chunks']} chunks "
                      f"damaged or unreadable; {escape(rebuild)}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)
    out_console.print(f"{store}: ok, {r['arrays']} arrays, {r['chunks']} chunks, {r['bytes'] / 1e6:.1f} MB read, "
                      f"every checksum and the manifest match", highlight=False, soft_wrap=True)


@app.command("show-labels")
@user_errors(interrupted="interrupted; --out was not written")
def show_labels(dataroot: Path = typer.Option(DEFAULT_SYNTH), version: str = typer.Option(SYNTH_VERSION),
                scene: Optional[str] = typer.Option(None, help="Scene name (default: the first)."),
                out: Path = typer.Option(Path("labels.png"), help="PNG to write."),
                n_frames: int = typer.Option(4, help="Target frames per radar to show."),
                frames: int = typer.Option(20, help="K, the radar sweeps overlaid."),
                overwrite: bool = typer.Option(False, help="Replace --out.")):
    """Render lidar ground truth of a few target frames with the radar points overlaid (paper colours)."""
    from labelgen.show import render_scene_labels
    out.parent.mkdir(parents=True, exist_ok=True)  # an unusable --out fails now, not after the rendering
    path = render_scene_labels(dataroot, version, scene, out, n_frames=n_frames, frames=frames, overwrite=overwrite)
    console.print(f"wrote {path}")


# ---------------------------------------------------------------- learning

@app.command()
@user_errors(interrupted="interrupted; last.pt in the run folder, if there, is a whole epoch: "
                         "continue with --resume, or start over with --overwrite")
def train(store: Path = typer.Option(DEFAULT_STORE, help="Store written by build-dataset."),
          frames: int = typer.Option(20, help="K, the radar sweeps aggregated per input: which inputs/k{K} of the store to learn from."),
          out: Optional[Path] = typer.Option(None, help="Run folder (default runs/k{K})."),
          epochs: int = typer.Option(12, help="Passes over the train split; the val split is scored after each, best.pt keeps the best."),
          batch_size: int = typer.Option(16, help="Frames per optimizer step."),
          lr: float = typer.Option(0.05, help="Learning rate at the start of the schedule (SGD with momentum)."),
          loss: str = typer.Option("lovasz", help="lovasz | ce | wce | lovasz+ce"),
          schedule: str = typer.Option("plateau", help="plateau (the paper's: lr x0.9 when val mIoU stalls 2 epochs) | cosine (down to 2% of --lr at the last epoch)."),
          width: Optional[int] = typer.Option(None, help="Base channels of the U-Net."),
          depth: Optional[int] = typer.Option(None, help="Down-sampling levels of the U-Net."),
          preset: Optional[str] = typer.Option(None, help="fast (default: depth 5, additive skips, one conv per decoder "
                                              "level, depthwise-separable convs; an eighth of small's FLOPs) | small "
                                              "(the plain U-Net, depth 4, 8x fast's FLOPs) | paper."),
          coords: Optional[bool] = typer.Option(None, "--coords/--no-coords",
                                                help="Add range and lateral position channels (CoordConv) to the input; off by default."),
          device: str = typer.Option("auto", help="auto | cpu | cuda"),
          seed: int = typer.Option(0, help="Seed of the weights' initialisation, the batch order and the augmentations."),
          loader_workers: int = typer.Option(0, help="DataLoader worker processes."),
          cache: bool = typer.Option(False, help="Hold the training split in memory."),
          resume: bool = typer.Option(False, help="Continue from last.pt in --out."),
          overwrite: bool = typer.Option(False, help="Replace an existing run in --out."),
          ddp: bool = typer.Option(False, help="DistributedDataParallel under torchrun (--batch-size is the global batch)."),
          threads: Optional[int] = typer.Option(None, help="torch threads (default: every core); on 2 cores two runs of --threads 1 side by side are faster than one after the other (bench/train_layout.py)."),
          channels_last: bool = typer.Option(False, "--channels-last/--no-channels-last",
                                             help="NHWC memory format: faster CPU convolutions; the same net up to float rounding."),
          init: Optional[Path] = typer.Option(None, help="Start from this checkpoint's weights (e.g. a synthetic-trained "
                                              "best.pt, to fine-tune on your store): fresh optimizer and schedule, epoch 0. "
                                              "It must have this store's grid and the same --width/--depth/--preset/--coords; "
                                              "another --frames is allowed. With --resume: leave it out, or name the one the run started from."),
          aug_dropout: float = typer.Option(0.0, help="Transfer augmentation: clear each occupied input cell with this "
                                            "probability (radar detection probability varies per scene and target). 0: off."),
          aug_clutter: float = typer.Option(0.0, help="Transfer augmentation: add this many spurious clusters per frame on "
                                            "average (Poisson), at random cells inside the field of view (label not ignore). 0: off."),
          aug_rotate: float = typer.Option(0.0, help="Transfer augmentation: rotate input and label about the radar by a "
                                           "uniform angle in [-DEG, DEG] degrees, both alike (street layouts at other headings). 0: off."),
          aug_shift: float = typer.Option(0.0, help="Transfer augmentation: shift input and label by uniform [-M, M] metres "
                                          "in x and y, both alike (street layouts at other offsets). 0: off."),
          teacher: Optional[Path] = typer.Option(None, help="Knowledge distillation: a calibrated checkpoint (occ calibrate) "
                                                 "of this grid and --frames whose probabilities are soft targets beside the labels."),
          distill_temperature: Optional[float] = typer.Option(None, help="With --teacher: the temperature T of teacher and "
                                                              "student softmax (default 1: the teacher's calibrated probabilities)."),
          distill_weight: Optional[float] = typer.Option(None, help="With --teacher: the weight of the T^2 x KL term added to "
                                                         "--loss (default 1)."),
          inputs: str = typer.Option("radar", help="The net's input channels: radar (the binary K-sweep grid) | "
                                     "radar+visibility (and its ray-traced free corridor: the cells a ray from the radar "
                                     "crosses before its first cluster, as the ray-trace baseline computes it). "
                                     "config.json and the checkpoint record it; eval, calibrate, export and predict follow it.")):
    """Train the occupancy U-Net (SGD, Lovász-softmax) from the store; writes runs/NAME/.

    The augmentations act on training frames only (never val); each is off by default and
    config.json's `augment` records those that are on."""
    from labelgen.store import open_store
    open_store(store)  # a missing or damaged store: one line now, before torch is even imported
    from occnet.learn.config import run_dir
    from occnet.learn.train import train as run
    from occnet.learn.train_config import train_config
    cfg = train_config(store, frames=frames, epochs=epochs, batch_size=batch_size, lr=lr, loss=loss, schedule=schedule,
                       preset=preset, width=width, depth=depth, coords=coords, seed=seed, loader_workers=loader_workers,
                       cache=cache, device=device, threads=threads, channels_last=channels_last, init=init,
                       aug_dropout=aug_dropout, aug_clutter=aug_clutter, aug_rotate=aug_rotate, aug_shift=aug_shift,
                       teacher=teacher, distill_temperature=distill_temperature, distill_weight=distill_weight,
                       inputs=inputs)
    summary = run(cfg, out=out or run_dir(frames), resume=resume, overwrite=overwrite, console=console, ddp=ddp)
    if not ddp or os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 reports
        out_console.print(json.dumps(summary, indent=1, default=str))
    if summary.get("interrupted"):  # train() said where it stopped; a script must not go on as if it finished
        raise typer.Exit(130)


@app.command("eval")
@user_errors(interrupted="interrupted; results finished before are kept, none was half-written; "
                         "rerun (with --overwrite to redo the finished ones)")
def eval_(store: Path = typer.Option(DEFAULT_STORE, help="The dataset store whose test split is scored."),
          frames: Optional[str] = typer.Option(None, help="K, the radar sweeps aggregated per input: one, or a list such as "
                                     "1,5,10,20 (each named model at each K; with no model named, the frames-vs-mIoU "
                                     "curve: ray trace and the nets of --runs at each K, the best ISM as a line). "
                                     "Default: the K of --checkpoint, else 20."),
          baseline: Optional[str] = typer.Option(None, help="Classic baselines, comma-separated: delta, gaussian, "
                                                 "raytrace, or all."),
          models: Optional[str] = typer.Option(None, help="Comma-separated delta, gaussian, raytrace, net, or all "
                                               "(net: --checkpoint, default runs/k{K}/best.pt); with --baseline, both."),
          checkpoint: Optional[Path] = typer.Option(None, help="A trained runs/NAME/best.pt: evaluates the net (one K)."),
          runs: Path = typer.Option(Path("runs"), help="Where the nets runs/k{K}/best.pt are found."),
          out: Path = typer.Option(Path("results"), help="Results folder: {model}_k{K}.json, frames_sweep.json."),
          device: str = typer.Option("auto"),
          ism_params: Optional[Path] = typer.Option(None, help="Take the ISM parameters from an earlier results folder "
                                                    "instead of searching on val (for a store without val, e.g. the real scene)."),
          overwrite: bool = typer.Option(False, help="Replace existing result files."),
          allow_window_mismatch: bool = typer.Option(False, help="Score a net even when K sweeps of the store span more "
                                                     "than 2x longer or shorter than the net's training windows.")):
    """Evaluate baselines and/or a trained net on the test split: IoU per class, mIoU, per channel and range.

    occ eval --baseline delta (Delta ISM, K = 20); --checkpoint runs/k20/best.pt (the net);
    --frames 1,5,10,20 (the frames curve); --models all (every baseline and the net)."""
    from labelgen.store import open_store
    frames = _parse_ints("--frames", frames) if frames is not None else None
    open_store(store)  # a missing or damaged store: one line now, before torch is even imported
    from occnet.eval import evaluate
    names = evaluate.model_names(baseline=baseline, models=models, checkpoint=checkpoint)
    done = evaluate.run(store, names, frames=frames, checkpoint=checkpoint, runs=runs, out=out, device=device,
                        ism_params=ism_params, overwrite=overwrite, allow_window_mismatch=allow_window_mismatch)
    if done and "ks" in done[0]:  # the frames curve
        sweep = done[0]
        t = Table("K", "ray trace mIoU", "net mIoU")
        for k in map(str, sweep["ks"]):  # frames_sweep's record, its K keys strings as in frames_sweep.json
            net = sweep["net"].get(k)
            t.add_row(k, f"{sweep['raytrace'][k]:.3f}", f"{net:.3f}" if net is not None else "-")
        out_console.print(t)
        ism = sweep["ism"]
        if ism and ism.get("miou") is not None:
            out_console.print(f"best ISM: {ism['method']} at K = {ism['K']}, mIoU {ism['miou']:.3f}")
        if not sweep["net"]:
            out_console.print(f"no net at any of these K in {runs} (runs/k{{K}}/best.pt): the curve holds ray trace "
                              "and the ISM only")
        out_console.print(f"wrote {Path(out) / 'frames_sweep.json'} and {sweep['figure']}")
        return
    t = Table("result", "occupied", "free", "unobserved", "mIoU")
    for r in done:
        if "iou" in r:
            i = r["iou"]
            t.add_row(r.get("name", "?"), *(f"{i[c]:.3f}" if i.get(c) is not None else "-" for c in ("occupied", "free", "unobserved")),
                      f"{r['miou']:.3f}")
    out_console.print(t)


@app.command()
@user_errors(interrupted="interrupted; REPORT.md was not updated")
def report(out: Path = typer.Option(Path("results"), help="The results folder: reads its results, writes REPORT.md and figures into it."),
           store: Optional[Path] = typer.Option(None, help=f"The store for the dataset section (default {DEFAULT_STORE}, if it exists)."),
           runs: Path = typer.Option(Path("runs")),
           overwrite: bool = typer.Option(False, help="Replace an existing REPORT.md.")):
    """Collect the *.json of --out (results/) into its REPORT.md (Table 1 vs the paper, frames curve, panels)."""
    from occnet.eval.report import summary, write_report
    path = write_report(out, store=store or (DEFAULT_STORE if DEFAULT_STORE.exists() else None), runs=runs, overwrite=overwrite)
    console.print(f"wrote {path}")
    out_console.print(summary(out).removeprefix("## "))

# ---------------------------------------------------------------- deployment: predict, map, render, export

@app.command()
@user_errors(interrupted="interrupted; finished scenes are kept in --out's .partial folder, rerun the same command to resume")
def predict(dataroot: Path = typer.Option(DEFAULT_SYNTH, help="nuScenes-format dataroot (radar only is read; lidar may be absent)."),
            version: str = typer.Option(SYNTH_VERSION, help="Version folder."),
            checkpoint: Optional[Path] = typer.Option(None, help="A trained runs/NAME/best.pt (torch)."),
            onnx: Optional[Path] = typer.Option(None, help="A model written by `occ export` (onnxruntime; torch is not imported)."),
            out: Path = typer.Option(Path("data/pred.zarr"), help="The prediction store to write (occnet/deploy/PRED_SCHEMA.md)."),
            scenes: Optional[str] = typer.Option(None, help="A count N (the first N) or comma-separated scene names (default: all)."),
            store: Optional[Path] = typer.Option(None, help="Predict the scenes of --split of this dataset store instead."),
            split: Optional[str] = typer.Option(None, help="With --store, the split: train | val | test (default test)."),
            sweeps: Optional[str] = typer.Option(None, help="all | keyframes (default: as the net's training store)."),
            stride: int = typer.Option(1, help="Sweeps between target frames of one radar (1: every sweep)."),
            workers: int = typer.Option(1, help="Scenes in parallel processes."),
            batch_size: int = typer.Option(32, help="Frames per net call."),
            device: str = typer.Option("auto", help="auto | cpu | cuda (torch backend)."),
            calibration: Optional[Path] = typer.Option(None, help="A calibration.json of `occ calibrate` for --checkpoint (default: the temperature the checkpoint carries)."),
            allow_window_mismatch: bool = typer.Option(False, help="Predict even when K sweeps here span more than 2x longer or shorter than the net's training windows."),
            overwrite: bool = typer.Option(False, help="Replace an existing --out / unfinished prediction.")):
    """Run the net on every target sweep of each radar: per-frame class probabilities, pose and tokens."""
    from labelgen.scenes import parse_scenes
    from occnet.deploy.predict import predict as run
    sel = parse_scenes(scenes, store, split)
    prog = _progress()
    task = prog.add_task("predict scenes", total=None, info="")

    def start(total, done):
        prog.start()
        prog.update(task, total=total, completed=done, info=f"{done} resumed" if done else "")

    def scene_done(name, n):
        prog.update(task, advance=1, info=f"{name}: {n} frames")
    with _bar(prog):
        s = run(dataroot, version, out, checkpoint=checkpoint, onnx=onnx, scenes=sel, sweeps=sweeps, stride=stride,
                workers=workers, device=device, batch_size=batch_size, overwrite=overwrite, on_start=start,
                on_scene=scene_done, allow_window_mismatch=allow_window_mismatch, calibration=calibration, store=store)
    console.print(f"wrote {out}: {s['frames']} frames of {s['scenes']} scenes, K={s['K']}, {s['backend']} "
                  f"in {s['seconds']:.1f} s ({s['frames'] / max(s['seconds'], 1e-9):.1f} frames/s)")


@app.command()
@user_errors(interrupted="interrupted; the checkpoint is unchanged unless the last line said it was written")
def calibrate(checkpoint: Path = typer.Option(Path("runs/k20/best.pt"), help="A trained checkpoint (best.pt)."),
              store: Optional[Path] = typer.Option(None, help="The dataset store: fit on its val split (default: the training store); with --split, the store to report on."),
              split: Optional[str] = typer.Option(None, help="Only report ECE before/after the checkpoint's temperature on this split of --store (train | val | test | all; information, nothing is fit)."),
              out: Optional[Path] = typer.Option(None, help="With --split: OUT.json and OUT.png (default: next to the checkpoint)."),
              label: Optional[str] = typer.Option(None, help="With --split: the panel's name."),
              max_frames: int = typer.Option(128, help="Frames of each split used (evenly spread over its scenes and radars)."),
              threads: Optional[int] = typer.Option(None, help="torch CPU threads."),
              overwrite: bool = typer.Option(False, help="Fit again a checkpoint that carries a temperature; with --split: replace an existing OUT.json / OUT.png.")):
    """Temperature scaling on the val split: T into the checkpoint, config.json and calibration.json, ECE + reliability.png."""
    from labelgen.common.errors import ConfigError
    from occnet.learn.calibration import calibrate as fit, evaluate_calibration
    if split is not None:
        if store is None:
            raise ConfigError("--split: reports ECE on a split of --store; pass --store STORE")
        dest = out or checkpoint.parent / f"calibration_{store.stem}_{split}"
        r = evaluate_calibration(checkpoint, store, dest, split, max_frames, label=label, overwrite=overwrite)
        e = next(iter(r["ece"].values()))
        console.print(f"wrote {Path(dest).with_suffix('.json')}: T = {r['temperature']:.4f}, ECE {e['before']['ece']:.4f} "
                      f"-> {e['after']['ece']:.4f} on {e['frames']} {split} frames of {store}")
        return
    if out is not None or label is not None:
        raise ConfigError(f"{'--out' if out is not None else '--label'}: only with --split (fitting writes next to "
                          f"the checkpoint)")
    r = fit(checkpoint, store, max_frames, threads=threads, overwrite=overwrite)
    c = r["calibration"]
    t = r["ece"].get("test") or r["ece"]["val"]
    console.print(f"wrote {checkpoint} + {checkpoint.parent / 'calibration.json'}: T = {c['temperature']:.4f} "
                  f"(val NLL {c['nll_before']:.4f} -> {c['nll_after']:.4f}), {t['split']} ECE "
                  f"{t['before']['ece']:.4f} -> {t['after']['ece']:.4f}")


@app.command("map")
@user_errors(interrupted="interrupted; maps written so far are whole files, rerun with --overwrite")
def map_(pred: Path = typer.Option(Path("data/pred.zarr"), help="A prediction store written by `occ predict`."),
         out: Path = typer.Option(Path("results/maps"), help="Folder for <scene>/<model>.npz/.png, maps.json, map_eval.json."),
         models: str = typer.Option("net", help="Sensor models: comma-separated net, delta, gaussian, raytrace, or all."),
         res: float = typer.Option(0.2, help="Map cell size, m."),
         store: Optional[Path] = typer.Option(None, help="A dataset store: fuse its lidar ground truth as the reference map and score each model against it."),
         ism_params: Optional[Path] = typer.Option(None, help="Results folder with the Delta/Gaussian ISM parameters chosen by `occ eval` (default: the mapper's hit/miss)."),
         scenes: Optional[str] = typer.Option(None, help="A count N (the first N of --pred) or comma-separated scene names (default: all of --pred)."),
         fusion: str = typer.Option("probabilistic", help="probabilistic: each frame's log-odds from the model's own evidence (the net's calibrated probabilities, the ISMs' log-odds) | classes: each frame's argmax class as a hit or miss."),
         export: Optional[str] = typer.Option(None, help="ros: also write <scene>/<model>.pgm + .yaml (map_server / nav2 map)."),
         visibility: str = typer.Option("gated", help="gated: under --fusion probabilistic the net's p_free counts only where a ray of the frame's radar reaches before a return (labelgen/visibility.py; at the gate.json of --gate-params, else at the built-in gate: hard blocker p_occ > 0.5, free below P = 0.4; make all and make real pass their val split's choice) | none: the net's p_free counts everywhere (the plain OctoMap update)."),
         gate_params: Optional[Path] = typer.Option(None, help="With --visibility gated: the gate.json (or its folder) of `occ map --choose-gate` on the net's own val split, whose blocker and free threshold the net's map takes."),
         choose_gate: bool = typer.Option(False, help="--pred holds --store's val scenes: choose the visibility gate's operating point on them (occnet/deploy/gate.py) into --out/gate.json and gate the net's maps at it."),
         workers: int = typer.Option(1, help="Scenes fused in parallel processes, the gate's val sweep too (the same maps and scores for any number)."),
         overwrite: bool = typer.Option(False, help="Replace maps in --out.")):
    """Fuse each scene's per-frame grids of all five radars into a global log-odds occupancy map (OctoMap update, occnet/deploy/mapping.py)."""
    from labelgen.scenes import parse_scenes
    from occnet.eval.evaluate import parse_models
    from occnet.deploy.mapping import SENSOR_MODELS, build_maps
    from occnet.deploy.fusion import MapParams
    models = parse_models(models, SENSOR_MODELS)
    params = MapParams(res=res, visibility=visibility)
    prog = _progress()
    task = prog.add_task("map scenes", total=None, info="")

    def progress(done, total, name):
        if not prog.live.is_started:
            prog.start()
        prog.update(task, total=total, completed=done, info=name)
    with _bar(prog):
        s = build_maps(pred, out, models, params, store=store, ism_params=ism_params,
                       scenes=parse_scenes(scenes), overwrite=overwrite,
                       progress=progress, fusion=fusion, gate_params=gate_params, choose_gate=choose_gate, workers=workers,
                       export=tuple(x.strip() for x in export.split(",") if x.strip()) if export else ())
    if "evaluation" in s:
        f3 = (lambda v: "-" if v is None else f"{v:.3f}")
        t = Table("sensor model", "free", "occupied", "mIoU", "false free", "occ. recall", "3-class mIoU", "cells",
                  title=f"map vs the lidar reference ({store}, fusion {fusion})")
        for m, r in s["evaluation"].items():
            t.add_row(m, f3(r["iou"]["free"]), f3(r["iou"]["occupied"]), f3(r["miou"]), f3(r["false_free_share"]),
                      f3(r["occupied_recall"]), f3(r["miou3"]), str(r["cells"]))
        out_console.print(t)
    console.print(f"wrote {len(s['scenes'])} scenes x {len(models)} maps to {out} in {s['total_seconds']:.1f} s")


@app.command()
@user_errors(interrupted="interrupted; --out was not written")
def render(pred: Path = typer.Option(Path("data/pred.zarr"), help="A prediction store written by `occ predict`."),
           scene: Optional[str] = typer.Option(None, help="Scene name (default: the first)."),
           out: Path = typer.Option(Path("results/drive.mp4"), help="Video to write: .mp4 (H.264, imageio-ffmpeg) or .gif."),
           every: int = typer.Option(1, help="Render every N-th RADAR_FRONT frame."),
           max_frames: Optional[int] = typer.Option(None, help="At most this many video frames."),
           overwrite: bool = typer.Option(False, help="Replace --out.")):
    """A video of the drive: radar clusters, the net's grid of each radar, the fused map growing."""
    from occnet.deploy.render import render_scene
    prog = _progress()
    task = prog.add_task("render", total=None, info="")

    def progress(done, total):
        if not prog.live.is_started:
            prog.start()
        prog.update(task, total=total, completed=done, info="")
    with _bar(prog):
        r = render_scene(pred, scene, out, every=every, max_frames=max_frames, overwrite=overwrite, progress=progress)
    console.print(f"wrote {r['path']} ({r['format']}, {r['frames']} frames at {r['fps']:.1f} fps, scene {r['scene']})")


@app.command()
@user_errors(interrupted="interrupted; --out was not written")
def export(checkpoint: Path = typer.Option(Path("runs/k20/best.pt"), help="A trained checkpoint."),
           out: Path = typer.Option(Path("model.onnx"), help="ONNX file to write."),
           store: Optional[Path] = typer.Option(None, help="Store whose test split verifies the export (default: the training store)."),
           max_frames: int = typer.Option(512, help="At most this many test frames for the check."),
           quantize: str = typer.Option("none", help="none (float32, the default: onnxruntime's int8 runs slower "
                                        "than float32 on CPU on the default preset's depthwise convs) | int8 "
                                        "(static QDQ with one weight scale per tensor and MinMax ranges, "
                                        "calibrated on the store's train split; reports the test-split mIoU "
                                        "change against float32)."),
           overwrite: bool = typer.Option(False, help="Replace --out.")):
    """Export the net to ONNX (opset 17, dynamic batch), verified with onnxruntime against torch."""
    from occnet.deploy.export import export_onnx
    r = export_onnx(checkpoint, out, store=store, overwrite=overwrite, max_frames=max_frames, quantize=quantize)
    if r["quantize"] == "int8":
        console.print(f"wrote {r['path']} (opset {r['opset']}, int8, calibrated on {r['calibration_frames']} train "
                      f"frames); int8 vs torch on {r['n_frames']} frames: max abs probability difference "
                      f"{r['max_abs_diff']:.2e}; test mIoU on {r['miou_frames']} frames of {r['store']}: float32 "
                      f"{r['miou_float32']:.4f}, int8 {r['miou_int8']:.4f}, change {r['miou_change']:+.4f}")
        return
    console.print(f"wrote {r['path']} (opset {r['opset']}); onnxruntime vs torch on {r['n_frames']} frames of "
                  f"{r['store']}: max abs probability difference {r['max_abs_diff']:.2e} (tolerance {r['tolerance']:g})")


@app.command("report-real")
@user_errors(interrupted="interrupted; REPORT.md was not updated")
def report_real(out: Path = typer.Option(Path("results-real"), help="Results of `occ eval` on the real store; REPORT.md is written into it."),
                store: Path = typer.Option(Path("data/real.zarr"), help="The real scene's store (all frames test)."),
                frames: str = typer.Option("1,3,5,10", help="The K values to tabulate (keyframes)."),
                synth_results: Optional[Path] = typer.Option(None, help="Results of the same methods on the synthetic "
                                                             "keyframe store, shown for context; its maps-val/gate.json names the gate of the gated map."),
                overwrite: bool = typer.Option(False, help="Replace an existing REPORT.md.")):
    """Write REPORT.md into --out for a real scene: per-class IoU and mIoU of every method at every K (in
    keyframes and seconds), whether the net beats every baseline, and each method's confusion matrix."""
    from occnet.eval.real_report import write_real_report
    frames = _parse_ints("--frames", frames)
    path = write_real_report(out, store, frames, synth_results=synth_results, overwrite=overwrite)
    console.print(f"wrote {path}")


if __name__ == "__main__":
    app(prog_name="occ")  # python -m cli (as torchrun runs it) names itself as the installed command does
