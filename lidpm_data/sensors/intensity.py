"""Measuring a sensor's intensity by range and incidence from its scans (:func:`measure_intensity`) into an
:class:`~lidpm_data.sensors.intensitymodel.IntensityModel` (the module docstring there says how)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..errors import DataError
from .intensitymodel import IntensityModel, fit_intensity


def image_returns(scan, n_rows: int | None = None, n_azimuth: int | None = None):
    """(range, incidence, intensity) of the returned cells of one scan: ``(xyz (N, 3), ring ids or None,
    intensity (N,))`` through :func:`lidpm_data.drive.rings.recover_rings` onto a range image (``n_rows`` /
    ``n_azimuth``: the grid, default the recovered one), or an organized ``(image (H, W, 3), intensity (H, W))``
    (NaN or all-zero points = no return). The incidence as the module docstring says."""
    from .raydrop import classify, image_cells, incidence_deg, recovered_grid

    if len(scan) == 2:
        xyz, ring, val = scan[0], None, scan[1]
    else:
        xyz, ring, val = scan
    xyz = np.asarray(xyz, np.float64)
    val = np.asarray(val, np.float64)
    if xyz.ndim == 3:
        img = xyz[..., :3].copy()
        if val.shape != img.shape[:2]:
            raise DataError(None, f"an organized scan needs one intensity per cell: {val.shape} for {img.shape[:2]}")
        img[(img == 0).all(axis=-1)] = np.nan
        vimg = np.where(np.isnan(img[..., 0]), np.nan, val)
    else:
        if xyz.ndim != 2 or xyz.shape[1] < 3 or val.shape != (len(xyz),):
            raise DataError(None, f"a scan must be N x 3 points with N intensities, got {xyz.shape}, {val.shape}")
        ok = np.isfinite(xyz[:, :3]).all(axis=1) & (np.abs(xyz[:, :3]).sum(axis=1) > 0)
        xyz, val = xyz[ok, :3], val[ok]
        ring = None if ring is None else np.asarray(ring)[ok]
        row, h, w = recovered_grid(xyz, ring, n_rows, n_azimuth)
        cell, idx = image_cells(xyz, row, h, w)
        img = np.full((h * w, 3), np.nan)
        vimg = np.full(h * w, np.nan)
        img[cell], vimg[cell] = xyz[idx], val[idx]
        img, vimg = img.reshape(h, w, 3), vimg.reshape(h, w)
    returned, _, filled = classify(img)
    inc = incidence_deg(filled)
    rng = np.linalg.norm(img, axis=-1)
    return rng[returned], inc[returned], vimg[returned]


def measure_intensity(scans: Iterable, *, n_rows: int | None = None, n_azimuth: int | None = None,
                      unit: str = "", source: str = "") -> IntensityModel:
    """Measure a sensor's intensity by range and incidence from its scans (each as :func:`image_returns` takes
    it). ``unit``: the intensity's scale as the data give it (the observed range is added)."""
    parts, n = [], 0
    for scan in scans:
        parts.append(image_returns(scan, n_rows, n_azimuth))
        n += 1
    if not parts:
        raise DataError(None, "no scans to measure the intensity on")
    rng, inc, val = (np.concatenate([p[k] for p in parts]) for k in range(3))
    fin = val[np.isfinite(val)]
    if len(fin):
        unit = f"{unit}{'; ' if unit else ''}observed {fin.min():.4g} to {fin.max():.4g}"
    return fit_intensity(rng, inc, val, scans=n, unit=unit, source=source)
