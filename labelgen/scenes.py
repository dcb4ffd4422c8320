"""Which scenes a command works on: a count, names, or a dataset store's split, resolved against a dataroot."""
from __future__ import annotations

import json

from .common.errors import ConfigError
from .nuscenes_io import DataError, NuScenesIndex


def parse_scenes(text: str | None = None, store=None, split: str = "test"):
    """The scenes a command line asks for, as `resolve_scenes` takes them: `text` a count N (the
    first N) or comma-separated names, or, with a dataset `store`, the scenes of its `split`;
    None (every scene) when neither is given; both given is refused (one would be ignored)."""
    if store is not None and text:
        raise ConfigError(f"scenes {text}: pass either --scenes or --store with --split, not both", param="scenes",
                          value=text)
    if store is not None:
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
