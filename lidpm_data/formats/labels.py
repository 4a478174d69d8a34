"""The SemanticKITTI label table (package data): names, RGB colours, learning map, moving classes."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

import numpy as np

#: Raw label ids of moving objects (moving-car ... moving-other-vehicle); removed from static maps.
MOVING_CLASSES: tuple[int, ...] = tuple(range(252, 260))
UNLABELED = 0
OUTLIER = 1


@lru_cache(maxsize=1)
def label_table() -> dict:
    """The table as loaded from ``resources/semantic_kitti_labels.json`` (colours already RGB)."""
    text = resources.files("lidpm_data").joinpath("resources/semantic_kitti_labels.json").read_text()
    return json.loads(text)


def label_names() -> dict[int, str]:
    return {int(k): v["name"] for k, v in label_table()["labels"].items()}


def name_to_id() -> dict[str, int]:
    return {v: k for k, v in label_names().items()}


def colour_lut() -> np.ndarray:
    """uint8 (65536, 3) RGB lookup indexed by semantic id; unknown ids are grey."""
    lut = np.full((1 << 16, 3), 128, dtype=np.uint8)
    for k, v in label_table()["labels"].items():
        lut[int(k)] = v["rgb"]
    return lut


def learning_lut() -> np.ndarray:
    """int64 (65536,) map raw semantic id -> learning class (0 = ignored)."""
    lut = np.zeros(1 << 16, dtype=np.int64)
    for k, v in label_table()["labels"].items():
        lut[int(k)] = v["learning"]
    return lut


def split_label(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split uint32 SemanticKITTI labels into (semantic = low 16 bits, instance = high 16 bits)."""
    raw = np.asarray(raw, dtype=np.uint32)
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def join_label(semantic: np.ndarray, instance: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`split_label`."""
    sem = np.asarray(semantic, dtype=np.uint32) & 0xFFFF
    if instance is None:
        return sem
    return sem | (np.asarray(instance, dtype=np.uint32) << 16)


def static_mask(semantic: np.ndarray) -> np.ndarray:
    """The LiDiff/LiDPM static filter ``1 < sem < 252``: drops unlabeled, outliers and moving classes."""
    sem = np.asarray(semantic)
    return (sem > OUTLIER) & (sem < MOVING_CLASSES[0])
