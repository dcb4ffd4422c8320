"""Where the real nuScenes scene lies: ../shared/nuscenes-real beside the repository (as in CI),
or $OCC_NUSCENES_REAL; and how the tests walk a dataroot with the devkit."""
import os
from pathlib import Path

REAL = Path(os.environ.get("OCC_NUSCENES_REAL", Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"))


def devkit_chain(nusc, first_sd_token):
    """A channel's sample_data tokens in prev/next order, from any record of the chain."""
    sd = nusc.get("sample_data", first_sd_token)
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    chain = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        chain.append(sd)
    return chain
