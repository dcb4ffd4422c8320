"""Realism check: sensor statistics of a synthetic dataroot against the real reference scene.

Usage: python -m bench.synth_stats [--dataroot DIR --version v1.0-synth] [--real DIR] [--scenes N]
                                   [--synth-store S.zarr ...] [--real-store R.zarr] [--seeds 0,1,2]
Without --dataroot, generates N (default 2) synthetic 20 s scenes into a temporary folder.
Statistics are over keyframes for both (the reference scene has keyframes only). Then, per radar and
for all five pooled (labelgen.synth.stats.radar_detail): clusters per sweep (mean, p10, p90), the share
of sweeps at the 125 cap, median range and share beyond 60 m, the range histogram in 10 m bins to 250 m,
RCS against range and the share of each cluster state, synthetic / real / ratio; the same for the synthetic
scenes that keep left (as scene-0916 does); the ego's pitch and roll and the lowest lidar return per azimuth
sector against the ego's ground plane and the ground plane's tilt under the ego, its sd and autocorrelation
(labelgen.synth.stats.ground_deviation); the share of clusters in the shadow of annotated vehicles; the share
of clusters with a neighbour of their sweep closer than a resolution cell (labelgen.synth.stats.cluster_neighbours).

Then the label-statistics coverage table: per range band (0-30, 30-60, 60-86 m) the real scene's
fractions of free / occupied / unobserved cells against the 10th-90th percentiles of the synthetic
scenes' (labelgen.store_stats). Both come from keyframe-only builds at stride 1 (the real scene's
regime): the given stores (e.g. make real's data/synth-kf.zarr and data/real.zarr), else ones built
here from the dataroots. Percentiles over 2 scenes say little: pass --dataroot data/synth or a store.
Then, per target radar and band, the shares of the target keyframe's clusters in lidar-unobserved, occupied and
free cells and occ_hit (labelgen.store_stats.radar_label_shares), synthetic / real / ratio, for all synthetic
scenes and for those that keep left; then per band how far each of those clusters lies from its nearest neighbour
of the sweep (labelgen.store_stats.cluster_spacing) and the lidar-occupied blobs per frame, all and those no
annotated object touches, with the share of them holding a cluster (occupied_blobs), synthetic / real;
then the realism targets (target_rows: those shares over the whole grid,
and per radar the clusters per sweep, median range and share beyond 60 m), each ratio against TARGET_FACTOR,
for all synthetic scenes, those that keep left and the enclosed lots (scene-0916's type; with their label shares).
Percentiles of 27 scenes still move by a few hundredths from world seed to world seed, so --seeds pools
the coverage over worlds of those seeds (--scenes each, generated and built here, about 2 min per 30
scenes on 2 cores), e.g. --scenes 30 --seeds 0,1,2: 81 moving-ego scenes.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from labelgen.build import BuildConfig, build_dataset
from labelgen.grid import GridSpec
from labelgen.store import open_store
from labelgen.store_stats import (SHARE_CLASSES, SPACING_EDGES_M, cluster_spacing, coverage_rows, occupied_blobs,
                                  radar_label_shares, radar_stats, scene_band_fractions)
from labelgen.synth import compare_stats, synth_stats, write_synth
from labelgen.lidar_gt import LabelParams
from labelgen.synth.stats import (annotation_masks, cluster_neighbours, compare_radar_detail, ground_deviation,
                                  radar_detail, vehicle_shadow_share)


def keyframe_store(root: Path, version: str, out: Path, split: str) -> Path:
    """A keyframes-only, stride-1 build (K = 1): the labels of every keyframe target."""
    build_dataset(root, version, out, BuildConfig(frames=(1,), stride=1, sweeps="keyframes", split_by=split), workers=2)
    return out


def _flat(d: dict) -> dict:
    """{'in_class': {'free': v}} -> {'in_class free': v}."""
    out = {}
    for k, v in d.items():
        out.update({f"{k} {k2}": v2 for k2, v2 in v.items()} if isinstance(v, dict) else {k: v})
    return out


def print_coverage(synth_stores: list, real_store: Path) -> int:
    gr = open_store(real_store)
    grid = GridSpec.from_dict(gr.attrs["grid"])
    syn, first = {}, None
    for k, path in enumerate(synth_stores):      # several worlds: scene names repeat, so key by world too
        gs = open_store(path)
        first = first or gs
        if GridSpec.from_dict(gs.attrs["grid"]) != grid:
            raise SystemExit(f"{path}: grid {gs.attrs['grid']} differs from the real store's {gr.attrs['grid']}")
        syn.update({f"{k}/{name}": v for name, v in scene_band_fractions(gs, grid).items()})
    real = scene_band_fractions(gr, grid)
    rows = coverage_rows(syn, real)
    print(f"\nlabel coverage: real {', '.join(real)} vs {len(syn)} synthetic scenes of {len(synth_stores)} "
          f"world(s) (keyframe targets, stride 1)")
    print(f"{'band (m)':<10} {'class':<11} {'real':>7} {'synth p10':>10} {'median':>8} {'p90':>7}  inside")
    for r in rows:
        print(f"{r['band']:<10} {r['class']:<11} {r['real']:>7.3f} {r['p_lo']:>10.3f} {r['synth_median']:>8.3f} "
              f"{r['p_hi']:>7.3f}  {'yes' if r['inside'] else 'NO'}")
    print(f"covered: {sum(r['inside'] for r in rows)} of {len(rows)}")
    rs, rr = radar_stats(first, grid), radar_stats(gr, grid)
    print(f"\nradar clusters of the target keyframe in the grid against the labels "
          f"(synthetic: {synth_stores[0]} / real)")
    a, b = _flat(rs), _flat(rr)
    for q in a:
        if q != "frames":
            print(f"{q:<24} {a[q]:>10.4f} {b[q]:>10.4f}")
    return 0


def _ratio(s: float, r: float) -> float:
    return s / r if r > 0 else float("inf") if s > 0 else 1.0


def print_spacing(synth_store: Path, real_store: Path) -> None:
    """Per range band: the share of the target keyframe's in-grid clusters whose nearest other cluster of the
    sweep lies in each distance bin (labelgen.store_stats.cluster_spacing), synth / real, and the share below 2 m."""
    gs, gr = open_store(synth_store), open_store(real_store)
    grid = GridSpec.from_dict(gr.attrs["grid"])
    syn, real = cluster_spacing(gs, grid), cluster_spacing(gr, grid)
    e = SPACING_EDGES_M
    bins = [f"{a:g}-{b:g}" if b != float("inf") else f"{a:g}+" for a, b in zip(e[:-1], e[1:])]
    print("\nnearest other cluster of the sweep (m), target-keyframe clusters in the grid, per band: share per bin, "
          "synth / real; below 2 m with the ratio")
    print(f"{'band (m)':<8} {'n synth':>8} {'n real':>7} " + " ".join(f"{b:>11}" for b in bins) + f" {'below 2 m':>20}")
    for band, r in real.items():
        sv = syn[band]
        cells = [f"{a:>5.2f} {b:>5.2f}" for a, b in zip(sv["shares"], r["shares"])]
        print(f"{band:<8} {sv['n']:>8} {r['n']:>7} " + " ".join(f"{c:>11}" for c in cells) +
              f" {sv['below_2m']:>6.2f} {r['below_2m']:>6.2f} {_ratio(sv['below_2m'], r['below_2m']):>6.2f}")


def print_blobs(synth_store: Path, real_store: Path, synth_root: Path, real_root: Path, synth_version: str,
                real_version: str) -> None:
    """Per range band: the lidar-occupied blobs per frame, the median blob's cells and the share of blobs
    holding a target-sweep cluster, then the same for the blobs no annotated object touches
    (labelgen.store_stats.occupied_blobs with labelgen.synth.stats.annotation_masks), synth / real."""
    gs, gr = open_store(synth_store), open_store(real_store)
    grid = GridSpec.from_dict(gr.attrs["grid"])
    syn = occupied_blobs(gs, grid, annotated=annotation_masks(synth_root, synth_version, gs, grid))
    real = occupied_blobs(gr, grid, annotated=annotation_masks(real_root, real_version, gr, grid))
    print("\nlidar-occupied blobs (8-connected) per target keyframe, per band: synth / real / ratio; median cells a "
          "blob; share of blobs holding a cluster of the target sweep")
    for p, what in (("", "all blobs"), ("unannotated_", "blobs no annotated object touches")):
        print(what)
        for band, r in real.items():
            s = syn[band]
            print(f"{band:<8} {s[p + 'per_frame']:>7.2f} {r[p + 'per_frame']:>7.2f} "
                  f"{_ratio(s[p + 'per_frame'], r[p + 'per_frame']):>6.2f}   {s[p + 'median_cells']:>6.1f} "
                  f"{r[p + 'median_cells']:>6.1f}   {s[p + 'hit_share']:>6.2f} {r[p + 'hit_share']:>6.2f}")


def print_ground(root: Path, version: str, real: Path, real_version: str) -> None:
    """The ego's pitch and roll and, per range band, the lowest lidar return per 2-degree sector in the ego
    frame (labelgen.synth.stats.ground_deviation), synth / real."""
    cut = LabelParams().z_min
    syn, rl = ground_deviation(root, version, cut), ground_deviation(real, real_version, cut)
    print("\nground against the ego's plane (LIDAR_TOP keyframes): synth / real")
    for q in ("pitch_deg", "roll_deg"):
        print(f"ego {q[:-4]} (deg) p5 / p50 / p95     " + " / ".join(f"{v:.2f}" for v in syn[q]) + "    "
              + " / ".join(f"{v:.2f}" for v in rl[q]))
    print("ground plane under the ego at 5-15 m against the ego (moving scenes): within-scene sd (deg), lag (s) its "
          "autocorrelation falls below 0.5, ego_pose's lag")
    for axis in ("pitch", "roll"):
        a, b = syn["tilt"][axis], rl["tilt"][axis]
        print(f"{axis:<6} " + " / ".join(f"{a[k]:.2f}" for k in ("sd_deg", "acf_half_s", "ego_pose_acf_half_s"))
              + "    " + " / ".join(f"{b[k]:.2f}" for k in ("sd_deg", "acf_half_s", "ego_pose_acf_half_s")))
    print(f"lowest return per 2-deg sector, ego frame (m): p10 / p50 / p90, share above the {cut:g} m ground cut")
    for band, r in rl["bands"].items():
        s = syn["bands"][band]
        print(f"{band + ' m':<10} " + " / ".join(f"{v:5.2f}" for v in s["lowest_z"]) + f"  {s['above_cut']:.3f}    "
              + " / ".join(f"{v:5.2f}" for v in r["lowest_z"]) + f"  {r['above_cut']:.3f}")


def print_label_shares(synth_store: Path, real_store: Path, scenes=None, title: str = "") -> None:
    """Per target radar and range band: the shares of the target keyframe's clusters in lidar-unobserved,
    occupied and free cells and occ_hit (labelgen.store_stats.radar_label_shares), synth / real / ratio."""
    gs, gr = open_store(synth_store), open_store(real_store)
    grid = GridSpec.from_dict(gr.attrs["grid"])
    syn, real = radar_label_shares(gs, grid, scenes), radar_label_shares(gr, grid)
    qs = SHARE_CLASSES + ("occ_hit", "occ_cells", "hit_cells")
    print(f"\ntarget-keyframe clusters against the labels per radar and band{title}: synth / real / ratio "
          "(occ_cells: lidar-occupied cells per frame; hit_cells: those holding a cluster)")
    print(f"{'radar':<12} {'band (m)':<8} {'n synth':>8} {'n real':>7} " + " ".join(f"{q:>22}" for q in qs))
    for ch in real:
        for band, r in real[ch].items():
            s = syn.get(ch, {}).get(band)
            if s is None:
                continue
            cells = [f"{s[q]:>7.3f} {r[q]:>7.3f} {_ratio(s[q], r[q]):>6.2f}" for q in qs]
            print(f"{ch.replace('RADAR_', ''):<12} {band:<8} {s['n']:>8.0f} {r['n']:>7.0f} " + " ".join(f"{x:>22}" for x in cells))


TARGET_FACTOR = 1.25   # the realism target: every ratio of print_targets within this factor of scene-0916's


def target_rows(detail_s: dict, detail_r: dict, shares_s: dict, shares_r: dict) -> list[tuple[str, float, float, float]]:
    """The realism targets, (quantity, synth, real, synth / real): the shares of the target keyframe's clusters in
    lidar-unobserved / occupied / free cells and occ_hit (radar_label_shares, all radars, whole grid), and per
    radar the clusters per sweep, median range and share beyond 60 m (radar_detail, keyframes, unfiltered)."""
    s, r = shares_s["ALL"]["all"], shares_r["ALL"]["all"]
    rows = [(f"share in {c} cells", s[c], r[c]) for c in SHARE_CLASSES] + [("occ_hit", s["occ_hit"], r["occ_hit"])]
    for ch in detail_r:
        if ch == "ALL":
            continue
        a, b, name = detail_s[ch], detail_r[ch], ch.replace("RADAR_", "")
        rows += [(f"{name} clusters/sweep", a["n"][0], b["n"][0]), (f"{name} median range (m)", a["median_m"], b["median_m"]),
                 (f"{name} share beyond 60 m", a["beyond_60"], b["beyond_60"])]
    return [(q, float(a), float(b), _ratio(a, b)) for q, a, b in rows]


def print_targets(rows: list, title: str = "") -> int:
    """Prints target_rows with a mark where a ratio lies outside TARGET_FACTOR; returns how many do."""
    print(f"\nrealism targets{title}: synth / real / ratio (within {TARGET_FACTOR}x?)")
    out = 0
    for q, a, b, ratio in rows:
        ok = 1.0 / TARGET_FACTOR <= ratio <= TARGET_FACTOR
        out += not ok
        print(f"{q:<34} {a:>9.3f} {b:>9.3f} {ratio:>6.2f}  {'yes' if ok else 'NO'}")
    print(f"outside {TARGET_FACTOR}x: {out} of {len(rows)}")
    return out


def synth_scenes(root: Path, version: str, **match) -> list[str]:
    """Names of the synthetic scenes whose synth_scene.json record has every field of `match`
    (e.g. side="left", scene_type="lot"); [] where the dataroot has no such table."""
    import json
    path = Path(root) / version / "synth_scene.json"
    if not path.is_file():
        return []
    return [r["name"] for r in json.loads(path.read_text()) if all(r.get(k) == v for k, v in match.items())]


def print_radar_detail(root: Path, version: str, real: Path, real_version: str, scenes=None, title: str = "") -> None:
    """Per radar (and all five pooled): cluster counts, the 125 cap, range histogram, RCS against range
    and cluster states, synthetic against real (keyframes, unfiltered clusters)."""
    rows = compare_radar_detail(radar_detail(root, version, scenes=scenes), radar_detail(real, real_version))
    chans = list(rows)
    print(f"\nradar per channel (keyframes, unfiltered){title}: synth / real / ratio")
    print(f"{'quantity':<34} " + " ".join(f"{c.replace('RADAR_', ''):>22}" for c in chans))
    for i, (q, *_) in enumerate(rows[chans[0]]):
        cells = []
        for c in chans:
            _, s, r, ratio = rows[c][i]
            cells.append(f"{s:>7.3g} {r:>7.3g} {ratio:>6.2f}" if ratio != float("inf") else f"{s:>7.3g} {r:>7.3g}    inf")
        print(f"{q:<34} " + " ".join(f"{x:>22}" for x in cells))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, help="synthetic dataroot (default: generate one)")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real")
    ap.add_argument("--real-version", default="v1.0-mini")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--synth-store", type=Path, nargs="+", help="keyframe store(s) of synthetic scenes, pooled "
                    "(default: build one)")
    ap.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], default=[],
                    help="also pool the coverage over worlds of these seeds (--scenes each), e.g. 0,1,2")
    ap.add_argument("--real-store", type=Path, help="keyframe store of the real scene (default: build one)")
    args = ap.parse_args()
    if not (args.real / args.real_version).is_dir():
        print(f"{args.real / args.real_version}: reference scene not found; pass --real")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataroot
        if root is None:
            t0 = time.perf_counter()
            root = write_synth(Path(tmp) / "synth", scenes=args.scenes, seed=args.seed)
            dt = time.perf_counter() - t0
            print(f"generated {args.scenes} x 20 s scenes in {dt:.1f} s ({dt / args.scenes:.1f} s per scene)")
        synth = synth_stats(root, args.version)
        real = synth_stats(args.real, args.real_version)
        print(f"synth: {synth['n_lidar_sweeps']} lidar / {synth['n_radar_sweeps']} radar keyframe sweeps; "
              f"real: {real['n_lidar_sweeps']} / {real['n_radar_sweeps']}")
        print(f"{'quantity':<40} {'synth':>10} {'real':>10} {'ratio':>7}")
        for name, s, r, ratio in compare_stats(synth, real):
            print(f"{name:<40} {s:>10.3f} {r:>10.3f} {ratio:>7.2f}")
        print_radar_detail(root, args.version, args.real, args.real_version)
        print_ground(root, args.version, args.real, args.real_version)
        # scene-0916 keeps left (Singapore): which side radar looks across the road is the driving side's
        left = synth_scenes(root, args.version, side="left")
        if left:
            print_radar_detail(root, args.version, args.real, args.real_version, scenes=left,
                               title=f", the {len(left)} keep-left scenes")
        ss, rs = vehicle_shadow_share(root, args.version), vehicle_shadow_share(args.real, args.real_version)
        print("\nshare of keyframe clusters within 70 m in the shadow of an annotated vehicle: synth / real / ratio")
        for ch in rs:
            print(f"{ch.replace('RADAR_', ''):<12} {ss[ch][0]:>7.3f} {rs[ch][0]:>7.3f} {_ratio(ss[ch][0], rs[ch][0]):>6.2f}")
        sn, rn = cluster_neighbours(root, args.version), cluster_neighbours(args.real, args.real_version)
        print("\nshare of keyframe clusters with another of their sweep within 0.4 m in range and 1 / 3.2 deg in azimuth"
              " (all radars; one cluster per resolution cell leaves few): synth / real")
        for band, (a1, a3, n) in rn.items():
            b1, b3, m = sn[band]
            print(f"{band:<22} {b1:>7.3f} {a1:>7.3f}   {b3:>7.3f} {a3:>7.3f}   n {m:>6} {n:>5}")
        sstores = args.synth_store or [keyframe_store(root, args.version, Path(tmp) / "synth-kf.zarr", "random")]
        rstore = args.real_store or keyframe_store(args.real, args.real_version, Path(tmp) / "real.zarr", "test")
        print_coverage(sstores, rstore)
        print_label_shares(sstores[0], rstore, title=f" ({sstores[0]})")
        if left:
            print_label_shares(sstores[0], rstore, scenes=left, title=f", the {len(left)} keep-left scenes")
        print_spacing(sstores[0], rstore)
        print_blobs(sstores[0], rstore, root, args.real, args.version, args.real_version)
        gr = open_store(rstore)
        grid = GridSpec.from_dict(gr.attrs["grid"])
        shares_r, detail_r = radar_label_shares(gr, grid), radar_detail(args.real, args.real_version)
        gs = open_store(sstores[0])
        print_targets(target_rows(radar_detail(root, args.version), detail_r, radar_label_shares(gs, grid), shares_r),
                      " (all synthetic scenes)")
        if left:
            print_targets(target_rows(radar_detail(root, args.version, scenes=left), detail_r,
                                      radar_label_shares(gs, grid, left), shares_r), f" (the {len(left)} keep-left scenes)")
        # scene-0916 is an enclosed parking lot: the world's scenes of that type, whose label coverage is like its
        # own, tell how much of a gap is the scene mix (open streets) rather than the sensors
        lots = synth_scenes(root, args.version, scene_type="lot")
        if lots:
            print_label_shares(sstores[0], rstore, scenes=lots, title=f", the {len(lots)} lot scenes")
            print_targets(target_rows(radar_detail(root, args.version, scenes=lots), detail_r,
                                      radar_label_shares(gs, grid, lots), shares_r), f" (the {len(lots)} lot scenes)")
        if args.seeds:
            pooled = []
            for seed in dict.fromkeys(args.seeds):    # each seed once
                wroot = write_synth(Path(tmp) / f"world{seed}", scenes=args.scenes, seed=seed, workers=2)
                pooled.append(keyframe_store(wroot, "v1.0-synth", Path(tmp) / f"world{seed}-kf.zarr", "random"))
            print(f"\npooled over the worlds of seeds {','.join(map(str, args.seeds))} ({args.scenes} scenes each):")
            print_coverage(pooled, rstore)
    return 0


if __name__ == "__main__":
    sys.exit(main())
