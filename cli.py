"""`occ`: the command line. Parses flags, calls into labelgen / occnet, reports. Nothing else."""
from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="occ: radar occupancy grids learned from lidar (Sless et al. 2019) on nuScenes-format data.\n\n"
                       "Typical run: occ synth; occ build-dataset --frames 1,5,10,20; occ train; "
                       "occ eval --baseline all; occ report.")
console = Console(stderr=True)
out_console = Console()

DEFAULT_SYNTH = Path("data/synth")
DEFAULT_STORE = Path("data/store.zarr")
SYNTH_VERSION = "v1.0-synth"


def user_errors(fn):
    """Turn a user's mistake (DataError, bad value) into one line on stderr and exit code 2."""
    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from labelgen.nuscenes_io import DataError
        try:
            return fn(*a, **kw)
        except DataError as e:
            console.print(f"[red]error:[/red] {e}", highlight=False, soft_wrap=True)
            raise typer.Exit(2)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]; finished work is kept, rerun the same command to resume")
            raise typer.Exit(130)
    return wrapper


def _progress():
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False)


def _parse_ints(flag: str, text: str) -> list[int]:
    from labelgen.nuscenes_io import DataError
    try:
        vals = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise DataError(f"{flag} {text!r}: expected comma-separated positive integers, e.g. 1,5,10,20") from None
    if not vals or any(v < 1 for v in vals):
        raise DataError(f"{flag} {text!r}: expected positive integers, e.g. 1,5,10,20")
    return sorted(set(vals))


def _missing_dataroot(dataroot: Path, version: str):
    from labelgen.nuscenes_io import DataError
    if not dataroot.exists():
        hint = "run `occ synth` first" if dataroot == DEFAULT_SYNTH else "check the path"
        raise DataError(f"{dataroot}: dataroot does not exist; {hint}, or pass --dataroot PATH --version {version}")


# ---------------------------------------------------------------- synth

@app.command()
@user_errors
def synth(out: Path = typer.Option(DEFAULT_SYNTH, help="Folder for the synthetic dataroot."),
          scenes: int = typer.Option(24, help="Number of 20 s scenes."),
          seed: int = typer.Option(0, help="World seed; same seed, same bytes."),
          version: str = typer.Option(SYNTH_VERSION, help="Version folder name (what --version reads)."),
          duration: float = typer.Option(20.0, help="Seconds per scene (nuScenes: 20)."),
          overwrite: bool = typer.Option(False, help="Replace an existing --out."),
          skip_existing: bool = typer.Option(False, help="Do nothing if --out already holds a dataroot of this version."),
          stats: bool = typer.Option(False, help="Print sensor statistics vs the real scene in ../shared/nuscenes-real.")):
    """Write a synthetic nuScenes-format dataroot from a procedural street world (lidar 20 Hz, 5 radars ~13 Hz)."""
    from labelgen import synth as S
    if skip_existing and (out / version / "scene.json").exists():
        console.print(f"{out}: synthetic dataroot exists, kept (use --overwrite to regenerate)")
    else:
        t0 = time.time()
        with _progress() as prog:
            task = prog.add_task("synth scenes", total=scenes, info="")
            S.write_synth(out, scenes=scenes, seed=seed, version=version, duration=duration, overwrite=overwrite,
                          progress=lambda done, total: prog.update(task, completed=done, info=""))
        console.print(f"wrote {out} ({scenes} scenes, version {version}) in {time.time() - t0:.1f} s")
    if stats:
        real = Path(__file__).resolve().parent.parent / "shared" / "nuscenes-real"
        rows = S.compare_stats(S.synth_stats(out, version), S.synth_stats(real, "v1.0-mini"))
        t = Table("quantity", "synth", "real", "ratio", title="synthetic vs real scene-0916")
        for q, a, b, r in rows:
            t.add_row(q, f"{a:.3g}", f"{b:.3g}", f"{r:.2f}")
        out_console.print(t)


# ---------------------------------------------------------------- dataset

def _print_summary(s: dict):
    t = Table("", "frames", title=f"{s['path']}: {s['frames']} frames, {s['scenes']} scenes, "
                                  f"{s['size_bytes'] / 1e6:.1f} MB")
    for k, v in s["per_split"].items():
        t.add_row(f"split {k}", f"{v} ({s['split_scenes'].get(k, 0)} scenes)")
    for k, v in s["per_channel"].items():
        t.add_row(k, str(v))
    out_console.print(t)
    out_console.print("class fractions: " + ", ".join(f"{k} {v:.3f}" for k, v in s["class_fraction"].items()))
    out_console.print("input density (occupied input cells): " + ", ".join(f"k{k} {v:.4f}" for k, v in s["input_density"].items()))
    if s["excluded"]:
        for name, why in s["excluded"].items():
            out_console.print(f"excluded {name}: {why}")


@app.command("build-dataset")
@user_errors
def build_dataset(dataroot: Path = typer.Option(DEFAULT_SYNTH, help="nuScenes-format dataroot."),
                  version: str = typer.Option(SYNTH_VERSION, help="Version folder, e.g. v1.0-trainval, v1.0-mini."),
                  out: Path = typer.Option(DEFAULT_STORE, help="The Zarr store to write."),
                  frames: str = typer.Option("20", help="Radar sweeps aggregated per input, one or more: 1,5,10,20."),
                  stride: int = typer.Option(0, help="Sweeps between target frames (default: the largest K, non-overlapping)."),
                  scenes: Optional[str] = typer.Option(None, help="A count N (the first N) or comma-separated scene names."),
                  input_radars: str = typer.Option("self", help="self: the target radar's sweeps (paper); all: all five radars."),
                  dynamic_filter: str = typer.Option("velocity", help="velocity | dynprop | both | none."),
                  max_speed: float = typer.Option(1.0, help="m/s; clusters with faster compensated velocity are dynamic."),
                  split: str = typer.Option("random", help="random (seeded 80/5/15 by scene) | official | test (all frames test)."),
                  seed: int = typer.Option(0, help="Split seed."),
                  min_ego_travel: float = typer.Option(5.0, help="m; scenes where the ego travels less are excluded."),
                  workers: int = typer.Option(1, help="Scenes processed in parallel processes."),
                  scheduler: Optional[str] = typer.Option(None, help="dask (a LocalCluster of --workers) or tcp://host:8786 (an existing dask cluster)."),
                  overwrite: bool = typer.Option(False, help="Replace an existing store / unfinished build.")):
    """Build the chunked Zarr store: lidar ground truth + radar inputs for every target radar sweep."""
    from labelgen.build import BuildConfig, build_dataset as run
    from labelgen.nuscenes_io import DataError
    from labelgen.radar_input import RadarParams
    ks = _parse_ints("--frames", frames)
    _missing_dataroot(dataroot, version)
    if workers < 1:
        raise DataError(f"--workers {workers}: expected at least 1")
    sel = None
    if scenes:
        sel = int(scenes) if scenes.isdigit() else [s.strip() for s in scenes.split(",") if s.strip()]
    try:
        radar = RadarParams(dynamic_filter=dynamic_filter, max_speed=max_speed)
    except ValueError as e:
        raise DataError(str(e)) from None
    cfg = BuildConfig(frames=tuple(ks), stride=stride, input_radars=input_radars, split=split, seed=seed,
                      min_ego_travel=min_ego_travel, radar=radar)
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
    try:
        s = run(dataroot, version, out, cfg, scenes=sel, workers=workers, overwrite=overwrite,
                on_scene=scene_done, on_start=start, scheduler=scheduler)
    finally:
        if prog.live.is_started:
            prog.stop()
    _print_summary(s)
    console.print(f"built {out} in {s['seconds']:.1f} s")


@app.command()
@user_errors
def inspect(store: Path = typer.Argument(DEFAULT_STORE, help="A store written by build-dataset.")):
    """Print the summary of an existing store: frames per split and channel, class fractions, size."""
    from labelgen.build import summarize
    _print_summary(summarize(store))


@app.command("show-labels")
@user_errors
def show_labels(dataroot: Path = typer.Option(DEFAULT_SYNTH), version: str = typer.Option(SYNTH_VERSION),
                scene: Optional[str] = typer.Option(None, help="Scene name (default: the first)."),
                out: Path = typer.Option(Path("labels.png"), help="PNG to write."),
                frames: int = typer.Option(4, help="Target frames per radar to show."),
                k: int = typer.Option(20, help="Radar sweeps overlaid.")):
    """Render lidar ground truth of a few target frames with the radar points overlaid (paper colours)."""
    from labelgen.show import render_scene_labels
    _missing_dataroot(dataroot, version)
    path = render_scene_labels(dataroot, version, scene, out, n_frames=frames, k=k)
    console.print(f"wrote {path}")


# ---------------------------------------------------------------- learning

@app.command()
@user_errors
def train(store: Path = typer.Option(DEFAULT_STORE, help="Store written by build-dataset."),
          frames: int = typer.Option(20, help="Which inputs/k{K} to learn from."),
          out: Optional[Path] = typer.Option(None, help="Run folder (default runs/k{K})."),
          epochs: int = typer.Option(12), batch_size: int = typer.Option(16), lr: float = typer.Option(0.05),
          loss: str = typer.Option("lovasz", help="lovasz | ce | wce | lovasz+ce"),
          width: Optional[int] = typer.Option(None, help="Base channels of the U-Net."),
          depth: Optional[int] = typer.Option(None, help="Down-sampling levels of the U-Net."),
          preset: Optional[str] = typer.Option(None, help="'paper' for the paper-sized U-Net."),
          device: str = typer.Option("auto", help="auto | cpu | cuda"),
          seed: int = typer.Option(0), workers: int = typer.Option(0, help="DataLoader worker processes."),
          cache: bool = typer.Option(False, help="Hold the training split in memory."),
          resume: bool = typer.Option(False, help="Continue from last.pt in --out."),
          overwrite: bool = typer.Option(False, help="Replace an existing run in --out.")):
    """Train the occupancy U-Net (SGD, Lovász-softmax) from the store; writes runs/NAME/."""
    from occnet.train import train as run
    kw = dict(epochs=epochs, batch_size=batch_size, lr=lr, loss=loss, preset=preset, device=device, seed=seed,
              workers=workers, resume=resume, cache=cache, overwrite=overwrite, console=console)
    if width is not None:
        kw["width"] = width
    if depth is not None:
        kw["depth"] = depth
    summary = run(store, frames=frames, out=out or Path(f"runs/k{frames}"), **kw)
    out_console.print(json.dumps(summary, indent=1, default=str))


@app.command("eval")
@user_errors
def eval_(store: Path = typer.Option(DEFAULT_STORE), frames: int = typer.Option(20),
          baseline: Optional[str] = typer.Option(None, help="delta | gaussian | raytrace | all"),
          checkpoint: Optional[Path] = typer.Option(None, help="A trained runs/NAME/best.pt."),
          frames_sweep: Optional[str] = typer.Option(None, help="e.g. 1,5,10,20: the frames-vs-mIoU curve (uses runs/k{K}/best.pt)."),
          runs: Path = typer.Option(Path("runs"), help="Where --frames-sweep finds runs/k{K}."),
          results: Path = typer.Option(Path("results")), device: str = typer.Option("auto"),
          overwrite: bool = typer.Option(False, help="Replace existing result files.")):
    """Evaluate baselines and/or a trained net on the test split: IoU per class, mIoU, per channel and range."""
    from labelgen.nuscenes_io import DataError
    from occnet import evaluate as E
    if not (baseline or checkpoint or frames_sweep):
        raise DataError("occ eval: pass --baseline, --checkpoint or --frames-sweep")
    done = []
    if baseline:
        names = ["delta", "gaussian", "raytrace"] if baseline == "all" else [baseline]
        for n in names:
            if n not in ("delta", "gaussian", "raytrace"):
                raise DataError(f"--baseline {n!r}: expected delta, gaussian, raytrace or all")
            done.append(E.evaluate_baseline(store, n, frames=frames, results_dir=results, overwrite=overwrite))
    if checkpoint:
        done.append(E.evaluate_checkpoint(store, checkpoint, results_dir=results, device=device, overwrite=overwrite))
    if frames_sweep:
        ks = _parse_ints("--frames-sweep", frames_sweep)
        cks = {k: runs / f"k{k}" / "best.pt" for k in ks if (runs / f"k{k}" / "best.pt").exists()}
        done.append(E.frames_sweep(store, ks, cks, results_dir=results))
    t = Table("result", "occupied", "free", "unobserved", "mIoU")
    for r in done:
        if "iou" in r:
            i = r["iou"]
            t.add_row(r.get("name", "?"), *(f"{i[c]:.3f}" if i.get(c) is not None else "-" for c in ("occupied", "free", "unobserved")),
                      f"{r['miou']:.3f}")
    out_console.print(t)


@app.command()
@user_errors
def report(results: Path = typer.Option(Path("results")), store: Optional[Path] = typer.Option(DEFAULT_STORE),
           runs: Path = typer.Option(Path("runs"))):
    """Collect results/*.json into results/REPORT.md (Table 1 vs the paper, frames curve, panels)."""
    from occnet.report import write_report
    path = write_report(results, store=store if store and store.exists() else None, runs_dir=runs)
    console.print(f"wrote {path}")
    out_console.print(Path(path).read_text().split("\n## ")[1] if "\n## " in Path(path).read_text() else "")


if __name__ == "__main__":
    app()
