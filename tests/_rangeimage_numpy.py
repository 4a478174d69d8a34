"""The map-visibility rule of :meth:`lidpm_data.drive.rangeimage.RangeImage.visible` as numpy masks over the bracket
lookups: an independent statement of what the compiled pass keeps, for the tests and ``bench_scene.py``."""

from __future__ import annotations

import numpy as np

from lidpm_data.drive.rangeimage import HIDDEN_MARGIN_PER_M, RangeImage
from lidpm_data.kernels import bracket

#: A slope table that makes the row search the plain binary search (:func:`lidpm_data.kernels.slope_table`).
BINARY_SEARCH = (np.zeros(1, np.int64), 0.0, -1.0)


def unanswered_or_hidden(image: RangeImage, points: np.ndarray, margin: float = 0.5,
                         margin_per_m: float = HIDDEN_MARGIN_PER_M, binary_search: bool = False,
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Two masks of ``points`` (the image's frame): ``unanswered`` (inside the field of view, no return on either
    bracketing ray) and ``hidden`` (both bracketing returns nearer than ``rho - margin - margin_per_m * rho``).
    ``binary_search``: rows by the binary search instead of the slope table."""
    p = np.asarray(points)[:, :3]
    b = image.beams
    rho, inside, ra, rb = bracket(p, np.arctan2(p[:, 1], p[:, 0], dtype=np.float64), *b.kernel_tables(),
                                  image.nearest3(), 3, *(BINARY_SEARCH if binary_search else b.slope_table))
    lead = rho - margin - margin_per_m * rho
    return inside & np.isinf(ra) & np.isinf(rb), inside & (ra < lead) & (rb < lead)
