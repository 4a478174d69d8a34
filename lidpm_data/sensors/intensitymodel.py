"""The measured intensity of a sensor's returns by range and incidence (:class:`IntensityModel`), as a sensor spec
carries it and draws from (:meth:`IntensityModel.sample`); it is measured by
:func:`lidpm_data.sensors.intensity.measure_intensity` (this module stays free of the range-image code, as
:mod:`~lidpm_data.sensors.dropmodel` is, so that the sensor spec can hold one).

**Measuring**: every scan becomes a range image as for the ray drop (:mod:`lidpm_data.sensors.raydrop`: rows =
rings top to bottom, each cell its nearest return); each returned cell with a finite intensity counts in its range
bin x incidence bin, the incidence from :func:`~lidpm_data.sensors.raydrop.incidence_deg` on the image with the
drops filled in (the estimator the ray drop uses; resimulation estimates it the same way on the resimulated image).
The bins are the drop model's (:data:`~lidpm_data.sensors.dropmodel.RANGE_EDGES_M`,
:data:`~lidpm_data.sensors.dropmodel.INCIDENCE_EDGES_DEG`) plus, per range bin, one more column pooled over all
incidences (returns of unknown incidence included). Per cell the model keeps the count and the :data:`QUANTILES`
of the intensity; a cell with fewer than :data:`MIN_COUNT` returns takes its range bin's pooled quantiles (and a
range bin with fewer, the quantiles of all returns); its count stays the measured one.

**Drawing** (resimulated points whose source has no intensity): ``u`` uniform in ``[QUANTILES[0], QUANTILES[-1]]``,
the intensity linear in ``u`` between the cell's quantiles (the central 98 % of the measured distribution);
unknown incidence (NaN) takes the range bin's pooled column.

The intensity keeps the scale of the data it was measured on (``unit`` says which; a KITTI scan's reflectance is
0-1, an Ouster's reflectivity 0-255): draw only for a target whose data share that scale.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import DataError
from .dropmodel import INCIDENCE_EDGES_DEG, RANGE_EDGES_M, bin_index

#: The quantile levels each cell keeps (draws come from the span between the first and the last).
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
#: A cell with fewer returns than this takes its range bin's pooled quantiles.
MIN_COUNT = 20


class IntensityModel(BaseModel):
    """Measured intensity of one sensor's returns: per range bin x incidence bin (+ a last column pooled over all
    incidences) the :data:`QUANTILES` of the intensity and the returns counted. Bins are half open
    ``[edge_i, edge_i+1)``, values beyond the last edge fall in the last bin."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_edges_m: tuple[float, ...] = Field(RANGE_EDGES_M, description="range bin edges, metres, increasing")
    incidence_edges_deg: tuple[float, ...] = Field(INCIDENCE_EDGES_DEG,
                                                   description="incidence bin edges, degrees, 0 = facing the ray")
    quantile_levels: tuple[float, ...] = Field(QUANTILES, description="the levels of `quantiles`, increasing")
    quantiles: tuple[tuple[tuple[float, ...], ...], ...] = Field(
        description="per range bin, per incidence bin and a last column pooled over all incidences: the intensity "
                    "at each quantile level (cells under min_count returns: their range bin's pooled values)")
    count: tuple[tuple[int, ...], ...] = Field(description="per range bin, per incidence bin (+ pooled): returns "
                                                           "measured there")
    min_count: int = Field(MIN_COUNT, ge=1, description="fewer returns than this: the cell takes pooled values")
    unit: str = Field("", description="the intensity's scale as the data give it (reader, observed range)")
    points: int = Field(0, ge=0, description="returns measured")
    scans: int = Field(0, ge=0, description="scans measured")
    source: str = Field("", description="where the statistics come from")

    @model_validator(mode="after")
    def _check(self) -> IntensityModel:
        nr, ni = len(self.range_edges_m) - 1, len(self.incidence_edges_deg) - 1
        if nr < 1 or np.any(np.diff(self.range_edges_m) <= 0):
            raise ValueError("range_edges_m must be at least two increasing values")
        if ni < 1 or np.any(np.diff(self.incidence_edges_deg) <= 0):
            raise ValueError("incidence_edges_deg must be at least two increasing values")
        lv = np.asarray(self.quantile_levels, np.float64)
        if len(lv) < 2 or np.any(np.diff(lv) <= 0) or lv[0] < 0 or lv[-1] > 1:
            raise ValueError("quantile_levels must be at least two increasing values in [0, 1]")
        q = np.asarray(self.quantiles, np.float64)
        if q.shape != (nr, ni + 1, len(lv)):
            raise ValueError(f"quantiles must be {nr} range bins x {ni + 1} incidence columns x {len(lv)} levels")
        if not np.isfinite(q).all() or np.any(np.diff(q, axis=-1) < 0):
            raise ValueError("quantiles must be finite and non-decreasing in the level")
        if np.asarray(self.count).shape != (nr, ni + 1) or np.any(np.asarray(self.count) < 0):
            raise ValueError(f"count must be {nr} range bins x {ni + 1} incidence columns of counts >= 0")
        return self

    def _cells(self, range_m, incidence) -> tuple[np.ndarray, np.ndarray]:
        rng = np.asarray(range_m, np.float64)
        inc = np.full(rng.shape, np.nan) if incidence is None else np.asarray(incidence, np.float64)
        ni = len(self.incidence_edges_deg) - 1
        ib = np.where(np.isfinite(inc), bin_index(self.incidence_edges_deg, np.nan_to_num(inc)), ni)
        return bin_index(self.range_edges_m, np.nan_to_num(rng)), ib

    def median(self, range_m, incidence=None) -> np.ndarray:
        """The cell median (linear between the levels around 0.5) for each range (m) and incidence (degrees;
        NaN / None = unknown: the range bin's pooled column)."""
        rb, ib = self._cells(range_m, incidence)
        q = np.asarray(self.quantiles, np.float64)[rb, ib]
        lv = np.asarray(self.quantile_levels, np.float64)
        k = int(np.clip(np.searchsorted(lv, 0.5), 1, len(lv) - 1))
        t = (0.5 - lv[k - 1]) / (lv[k] - lv[k - 1])
        return q[..., k - 1] + t * (q[..., k] - q[..., k - 1])

    def sample(self, range_m, incidence, u) -> np.ndarray:
        """Intensities drawn for each range / incidence: ``u`` uniform draws in [0, 1) (one per value) mapped onto
        ``[levels[0], levels[-1]]`` and through the cell's quantile function (linear between the levels)."""
        rb, ib = self._cells(range_m, incidence)
        q = np.asarray(self.quantiles, np.float64)[rb, ib]  # (..., L)
        lv = np.asarray(self.quantile_levels, np.float64)
        level = lv[0] + np.asarray(u, np.float64) * (lv[-1] - lv[0])
        k = np.clip(np.searchsorted(lv, level, side="right"), 1, len(lv) - 1)
        t = (level - lv[k - 1]) / (lv[k] - lv[k - 1])
        lo = np.take_along_axis(q, (k - 1)[..., None], axis=-1)[..., 0]
        hi = np.take_along_axis(q, k[..., None], axis=-1)[..., 0]
        return lo + t * (hi - lo)


def fit_intensity(range_m, incidence, intensity, *, scans: int = 0, unit: str = "", source: str = "",
                  range_edges=RANGE_EDGES_M, incidence_edges=INCIDENCE_EDGES_DEG,
                  levels=QUANTILES, min_count: int = MIN_COUNT) -> IntensityModel:
    """The :class:`IntensityModel` of returns given as arrays: range (m), incidence (degrees, NaN = unknown) and
    intensity (non-finite values are left out). A :class:`DataError` when no return has a finite intensity."""
    rng = np.asarray(range_m, np.float64).reshape(-1)
    inc = np.asarray(incidence, np.float64).reshape(-1)
    val = np.asarray(intensity, np.float64).reshape(-1)
    if not len(rng) == len(inc) == len(val):
        raise DataError(None, f"{len(rng)} ranges, {len(inc)} incidences and {len(val)} intensities")
    ok = np.isfinite(val) & np.isfinite(rng)
    rng, inc, val = rng[ok], inc[ok], val[ok]
    if not len(val):
        raise DataError(None, "no return with a finite intensity to measure")
    nr, ni = len(range_edges) - 1, len(incidence_edges) - 1
    rb = bin_index(range_edges, rng)
    ib = np.where(np.isfinite(inc), bin_index(incidence_edges, np.nan_to_num(inc)), ni)
    lv = np.asarray(levels, np.float64)
    overall = np.quantile(val, lv)
    q = np.zeros((nr, ni + 1, len(lv)))
    count = np.zeros((nr, ni + 1), np.int64)
    for r in range(nr):
        in_r = rb == r
        count[r, ni] = int(in_r.sum())
        pooled = np.quantile(val[in_r], lv) if count[r, ni] >= min_count else overall
        q[r, ni] = pooled
        for i in range(ni):
            cell = in_r & (ib == i)
            count[r, i] = int(cell.sum())
            q[r, i] = np.quantile(val[cell], lv) if count[r, i] >= min_count else pooled
    q = np.maximum.accumulate(np.round(q, 5), axis=-1)  # rounding must not break the order
    return IntensityModel(range_edges_m=tuple(float(v) for v in range_edges),
                          incidence_edges_deg=tuple(float(v) for v in incidence_edges),
                          quantile_levels=tuple(float(v) for v in lv),
                          quantiles=tuple(tuple(tuple(float(v) for v in c) for c in r) for r in q),
                          count=tuple(tuple(int(v) for v in r) for r in count), min_count=min_count,
                          unit=unit, points=int(len(val)), scans=scans, source=source)
