"""The paper's class colours (labelgen.grid.LABEL_COLORS) as 8-bit images, for every picture of a grid."""
from __future__ import annotations

import numpy as np

from ..grid import LABEL_COLORS

PAPER_GRAY = np.zeros(256, np.uint8)   # label code -> 8-bit gray of LABEL_COLORS
PAPER_GRAY[list(LABEL_COLORS)] = [round(255 * v) for v in LABEL_COLORS.values()]


def class_rgb(codes: np.ndarray) -> np.ndarray:
    """Class codes (H, W) -> RGB uint8 (H, W, 3) in the paper's grays, no flip or scaling."""
    return np.repeat(PAPER_GRAY[np.asarray(codes, np.uint8)][..., None], 3, axis=2)
