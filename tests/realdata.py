"""Where the real nuScenes scene lies: ../shared/nuscenes-real beside the repository (as in CI),
or $OCC_NUSCENES_REAL."""
import os
from pathlib import Path

REAL = Path(os.environ.get("OCC_NUSCENES_REAL", Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"))
