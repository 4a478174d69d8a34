"""The measured ray drop of a sensor as a sensor spec carries it (:class:`RayDropModel`; measured and applied by
:mod:`lidpm_data.sensors.raydrop`). Kept apart so the spec needs nothing but this table."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import DataError

#: Range edges (m) and incidence edges (degrees) of the tables.
RANGE_EDGES_M = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 60.0, 80.0, 120.0)
INCIDENCE_EDGES_DEG = (0.0, 30.0, 45.0, 60.0, 70.0, 80.0, 90.0)
#: The largest modelled drop probability.
MAX_DROP = 0.99


class RayDropModel(BaseModel):
    """Measured ray drop of one sensor: ``P(drop) = drop[row][range bin] * incidence_factor[incidence bin]``
    (clipped to :data:`MAX_DROP`). Rows top to bottom as ``Sensor.elevation_deg``; bins are half open
    ``[edge_i, edge_i+1)``, ranges beyond the last edge fall in the last bin."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_edges_m: tuple[float, ...] = Field(RANGE_EDGES_M, description="range bin edges, metres, increasing")
    incidence_edges_deg: tuple[float, ...] = Field(INCIDENCE_EDGES_DEG,
                                                   description="incidence bin edges, degrees, 0 = facing the ray")
    drop: tuple[tuple[float, ...], ...] = Field(description="per row (top to bottom), per range bin: drop share")
    incidence_factor: tuple[float, ...] = Field(description="per incidence bin: factor on the row x range share")
    n_azimuth: int | None = Field(None, gt=0, description="columns of the sensor the blocked runs refer to")
    blocked: tuple[tuple[tuple[int, int], ...], ...] | None = Field(
        None, description="per row (top to bottom), the column runs [start, stop) that never return (the car's own "
                          "body): returned in fewer than 10 % of the measured scans; None = none measured")
    rays: int = Field(0, ge=0, description="rays (returns + drops) the model was measured on")
    drops: int = Field(0, ge=0, description="drops among them")
    scans: int = Field(0, ge=0, description="scans measured")
    source: str = Field("", description="where the statistics come from")

    @model_validator(mode="after")
    def _check(self) -> RayDropModel:
        nr, ni = len(self.range_edges_m) - 1, len(self.incidence_edges_deg) - 1
        if nr < 1 or np.any(np.diff(self.range_edges_m) <= 0):
            raise ValueError("range_edges_m must be at least two increasing values")
        if ni < 1 or np.any(np.diff(self.incidence_edges_deg) <= 0):
            raise ValueError("incidence_edges_deg must be at least two increasing values")
        if not self.drop or any(len(row) != nr for row in self.drop):
            raise ValueError(f"drop needs one row per beam, each with {nr} range bins")
        if len(self.incidence_factor) != ni:
            raise ValueError(f"incidence_factor needs {ni} values")
        if np.any(np.asarray(self.drop) < 0) or np.any(np.asarray(self.drop) >= 1):
            raise ValueError("drop shares must be in [0, 1)")
        if np.any(np.asarray(self.incidence_factor) < 0):
            raise ValueError("incidence factors must be >= 0")
        if self.blocked is not None:
            if self.n_azimuth is None or len(self.blocked) != len(self.drop):
                raise ValueError("blocked needs n_azimuth and one list of column runs per row")
            for runs in self.blocked:
                for a, b in runs:
                    if not 0 <= a < b <= self.n_azimuth:
                        raise ValueError(f"blocked run [{a}, {b}) is outside 0-{self.n_azimuth} columns")
        return self

    @property
    def n_rows(self) -> int:
        return len(self.drop)

    @property
    def mean_drop(self) -> float:
        """The measured share of rays that dropped (drops / rays)."""
        return self.drops / self.rays if self.rays else 0.0

    def blocked_mask(self) -> np.ndarray | None:
        """(rows, n_azimuth) bool: the blocked cells (None where none were measured)."""
        if self.blocked is None:
            return None
        m = np.zeros((self.n_rows, int(self.n_azimuth)), bool)
        for r, runs in enumerate(self.blocked):
            for a, b in runs:
                m[r, a:b] = True
        return m

    def probability(self, row: np.ndarray, range_m: np.ndarray, incidence: np.ndarray | None = None) -> np.ndarray:
        """Drop probability of rays by row (0 = top), range (m) and incidence (degrees; ``NaN`` or None =
        unknown: factor 1)."""
        row = np.asarray(row, np.int64)
        if row.size and (row.min() < 0 or row.max() >= self.n_rows):
            raise DataError(None, f"ray-drop model has {self.n_rows} rows; got row {int(row.max())}")
        table = np.asarray(self.drop, np.float64)
        p = table[row, bin_index(self.range_edges_m, range_m)]
        if incidence is not None:
            inc = np.asarray(incidence, np.float64)
            f = np.asarray(self.incidence_factor, np.float64)[bin_index(self.incidence_edges_deg, np.nan_to_num(inc))]
            p = p * np.where(np.isfinite(inc), f, 1.0)
        return np.clip(p, 0.0, MAX_DROP)


def bin_index(edges, values) -> np.ndarray:
    """Bin of each value among ``edges`` (below the first: bin 0; beyond the last: the last bin)."""
    e = np.asarray(edges, np.float64)
    return np.clip(np.searchsorted(e, np.asarray(values, np.float64), side="right") - 1, 0, len(e) - 2)
