"""Which scenes a command works on: a count, names, or a dataset store's split, resolved against a dataroot."""
from __future__ import annotations

import json

import numpy as np

from .common.errors import ConfigError
from .nuscenes_io import DataError, NuScenesIndex


def parse_scenes(text: str | None = None, store=None, split: str | None = None):
    """The scenes a command line asks for, as `resolve_scenes` takes them: `text` a count N (the
    first N) or comma-separated names, or, with a dataset `store`, the scenes of its `split` (default
    test); None (every scene) when neither is given; both given, or a split without a store, is
    refused (one would be ignored)."""
    if store is not None and text:
        raise ConfigError(f"scenes {text}: pass either --scenes or --store with --split, not both", param="scenes",
                          value=text)
    if store is None and split is not None:
        raise ConfigError(f"split {split}: a split is of a dataset store; pass --store with it (or --scenes)",
                          param="split", value=split)
    if store is not None:
        split = "test" if split is None else split
        from .store import open_store
        a = open_store(store).attrs.asdict()
        if split not in a["split"]:
            raise ConfigError(f"split {split!r}: expected train, val or test", param="split", value=split)
        if not a["split"][split]:
            raise ConfigError(f"split {split}: {store} has no {split} scenes", param="split", value=split)
        return a["split"][split]
    if text:
        text = str(text).strip()
        return int(text) if text.isdigit() else [s.strip() for s in text.split(",") if s.strip()]
    return None


def check_store_scenes(store, names, index: NuScenesIndex) -> None:
    """The scenes `names` of a dataset store must be the dataroot's scenes of those names (names alone
    collide across worlds): each scene's first target sweep token in the store must be one of the
    dataroot's sample_data. DataError (one line naming both) otherwise."""
    from .store import open_store, read_array
    g = open_store(store)
    a = g.attrs.asdict()
    idx, rows = np.unique(read_array(g, "frames/scene").astype(np.int64), return_index=True)
    first = dict(zip(idx.tolist(), rows.tolist()))  # scene index -> its first row
    position = {s: i for i, s in enumerate(a["scenes"])}
    sample_data = index.by_token["sample_data"]
    for name in names:
        i = position.get(name)
        if i not in first:  # not a scene of the store, or one it holds no frames of
            continue
        token = bytes(read_array(g, "frames/token", first[i])).decode("ascii", "replace")
        if token not in sample_data:
            raise DataError(f"{store}: scene {name}'s target sweep {token} is not in {index.dataroot / index.version}; "
                            f"the store was built from {a.get('dataroot')} ({a.get('version')}): pass that --dataroot")


def resolve_scenes(index: NuScenesIndex, scenes) -> list[str]:
    """scenes: None (all), an int N (the first N), or a list of names."""
    names = index.scene_names
    if not names:
        raise DataError(f"{index.dataroot / index.version / 'scene.json'}: no scenes, expected at least one")
    if scenes is None:
        return names
    if isinstance(scenes, int):
        if scenes < 1:
            raise ConfigError(f"scenes {scenes}: expected a positive count or scene names", param="scenes", value=scenes)
        if scenes > len(names):  # the first N of fewer is not what was asked for
            raise ConfigError(f"scenes {scenes}: {index.dataroot / index.version} has {len(names)} scenes; pass at most "
                              f"{len(names)} (or leave --scenes out for all)", param="scenes", value=scenes)
        return names[:scenes]
    unknown = [s for s in scenes if s not in index.scene_by_name]
    if unknown:
        raise ConfigError(f"scenes: unknown scene {unknown[0]!r} in {index.dataroot / index.version} "
                          f"(it has {len(names)} scenes, e.g. {', '.join(names[:3])})", param="scenes", value=scenes)
    return list(dict.fromkeys(scenes))


SCENE_TYPE_TABLE = "synth_scene.json"  # occ synth's own table (the devkit ignores it): each scene's layout type


def scene_strata(index: NuScenesIndex, names: list[str]) -> dict[str, str]:
    """Scene name -> its stratum for the random split (labelgen.build.assign_split): the location of
    its log (nuScenes' four areas: the city, and with it the driving side) and, on an `occ synth`
    dataroot, its layout type (street, lot, ...; synth_scene.json), as "location/type"."""
    types, path = {}, index.dataroot / index.version / SCENE_TYPE_TABLE
    if path.is_file():
        try:
            types = {r["name"]: str(r["scene_type"]) for r in json.loads(path.read_text())}
        except (ValueError, KeyError, TypeError) as e:
            raise DataError(f"{path}: expected a JSON list of records with name and scene_type ({e}); fix it, "
                            "or pass --no-stratify") from None
    return {n: "/".join(x for x in (index.scene_location(n), types.get(n, "")) if x) for n in names}
