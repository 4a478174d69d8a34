"""The typed configuration of ``lidpm-data build`` (defaults = LiDiff / LiDPM data preparation).

Every field names the stage whose results it changes (``stage`` in its JSON schema extra); a store records
a digest of each stage's parameters next to that stage's outputs, so a changed parameter makes exactly the
affected outputs stale. Load from YAML with :meth:`BuildConfig.from_yaml`; unknown keys are refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..errors import DataError

# STAGES (in dependency order: raw copies the scans, map aggregates each sequence, crop cuts the input and
# the ground truth of every scan, sample draws the fixed-size clouds) and LEGACY_VALUES live beside the
# digests, which readers compute without pydantic
from .stage_digests import LEGACY_VALUES, STAGES, digest_params  # noqa: F401


def _f(default, stage: str | None, description: str, **kw):
    return Field(default, description=description, json_schema_extra={"stage": stage}, **kw)


#: How the map drops moving things: by the labels (252-259 and the unlabelled ids), by visibility (another scan
#: saw through the point), both, or neither.
DYNAMIC_MODES = ("labels", "visibility", "both", "none")


class BuildConfig(BaseModel):
    """Parameters of the four build stages. Distances in metres, counts in points."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["lidpm-build"] = _f("lidpm-build", None, "identifies this config")

    # --- map (reference.md §2.4)
    static_label_min: int = _f(1, "map", "keep semantic ids strictly above this (drops 0 unlabeled, 1 outlier)")
    static_label_max: int = _f(252, "map", "keep semantic ids strictly below this (drops moving 252-259)")
    map_min_range: float = _f(3.5, "map", "drop scan points with range (x, y, z) <= this before aggregating", ge=0)
    map_voxel: float = _f(0.1, "map", "dedupe grid; one original point kept per voxel", gt=0)
    map_index_cell: float = _f(10.0, "map", "x/y column size of the map's spatial index", gt=0)
    map_chunk_scans: int = _f(16, None, "scans per leaf of the aggregation tree (memory/parallelism only; "
                              "the map does not depend on it)", ge=1)
    map_dynamic: Literal["auto", "labels", "visibility", "both", "none"] = _f(
        "auto", "map", "what removes moving things from the map: labels (semantic 252-259 and ids <= 1 go), "
        "visibility (a point another scan saw through goes), both, none; auto = labels when the sequence has "
        "labels, else visibility")
    visibility_window: int = _f(10, "map", "visibility: scans on either side whose rays test a scan's points", ge=1)
    visibility_margin: float = _f(0.3, "map", "visibility: a ray sees through a point when it returns at least "
                                  "this much beyond it (m)", ge=0)
    visibility_margin_per_m: float = _f(0.01, "map", "visibility: extra margin per metre of distance", ge=0)
    visibility_min_seen: int = _f(1, "map", "visibility: a point is dynamic when this many scans saw through it",
                                  ge=1)
    deskew: Literal["auto", "on", "off"] = _f(
        "auto", "map", "undo the sweep's motion distortion before scans enter the map (constant velocity between "
        "poses, per-point times from the sweep); auto = on when the scans are as the sensor recorded them (their "
        "rings fit their lasers' cones) and the source does not declare them instantaneous (synthetic worlds "
        "without --sweep), off for motion-compensated files such as SemanticKITTI's")
    sweep_direction: Literal["file", "cw", "ccw"] = _f(
        "file", "map", "deskew: turning direction; file = the direction the points turn in, in file order")
    sweep_start_deg: float | None = _f(
        None, "map", "deskew: azimuth where the sweep starts; None = where the scan's rings start in the file")

    # --- crop (reference.md §2.5)
    input_min_range: float = _f(3.5, "crop", "input scan keeps range > this", ge=0)
    input_max_range: float = _f(50.0, "crop", "input scan keeps range < this", gt=0)
    input_min_z: float = _f(-4.0, "crop", "input scan keeps z > this (lidar frame)")
    input_static_filter: bool = _f(False, "crop", "also apply the static label filter to the input scan "
                                   "(LiDiff/LiDPM training data); False = the scan as the sensor saw it")
    gt_max_range: float = _f(50.0, "crop", "ground truth keeps map points closer than this to the pose (world)",
                             gt=0)
    gt_min_z: float = _f(-4.0, "crop", "ground truth keeps z > this (lidar frame)")
    viewpoint_voxel: float = _f(10.0, "crop", "viewpoint mask grid: keep ground truth in cells the scan "
                                "occupies (open3d VoxelGrid semantics)", gt=0)

    # --- sample (reference.md §2.5-2.6)
    n_scan: int = _f(18000, "sample", "farthest-point sample of the input scan", ge=1)
    fps_method: Literal["fpsample", "exact"] = _f(
        "fpsample", "sample", "FPS implementation: fpsample (QuickFPS, fast) or exact (open3d's selection "
        "point for point, ~4x slower)")
    n_gt: int = _f(180000, "sample", "uniform sample of the ground truth (tiled when smaller)", ge=1)
    n_disc: int = _f(1000, "sample", "points of the ground disc (completion start cloud only)", ge=0)
    disc_radius: float = _f(3.5, "sample", "ground disc radius", gt=0)
    lidar_height: float = _f(1.73, "sample", "ground disc at z = -lidar_height", gt=0)
    seed: int = _f(0, "sample", "base seed; each scan draws from (seed, sequence, scan index)", ge=0)

    @model_validator(mode="after")
    def _check(self) -> BuildConfig:
        if self.input_max_range <= self.input_min_range:
            raise ValueError("input_max_range must be greater than input_min_range")
        if self.static_label_max <= self.static_label_min + 1:
            raise ValueError("static_label_max must exceed static_label_min + 1 (no label would pass)")
        return self

    # ------------------------------------------------------------------ helpers
    @classmethod
    def stage_of(cls, name: str) -> str | None:
        extra = cls.model_fields[name].json_schema_extra or {}
        return extra.get("stage")  # type: ignore[union-attr]

    def stage_params(self, stage: str) -> dict:
        """The fields that change ``stage``'s results."""
        return {k: v for k, v in self.model_dump().items() if self.stage_of(k) == stage}

    def stage_digest(self, stage: str) -> str:
        """Digest of :meth:`stage_params`. A field added after stores existed is left out while it has the
        value that reproduces the older behaviour, so those stores' records stay current."""
        return digest_params(self.stage_params(stage))

    def changed_stages(self, other: BuildConfig) -> dict[str, list[str]]:
        """{stage: [changed fields]} between ``self`` and ``other``."""
        a, b = self.model_dump(), other.model_dump()
        out: dict[str, list[str]] = {}
        for k in a:
            st = self.stage_of(k)
            if st is not None and a[k] != b[k]:
                out.setdefault(st, []).append(k)
        return out

    @classmethod
    def from_store(cls, stored: dict) -> BuildConfig:
        """The config recorded in a store. Fields added since keep what older stores were built with:
        a store without ``fps_method`` was sampled with the exact FPS."""
        return cls(**{**{k: v for k, v in LEGACY_VALUES.items() if k not in stored}, **stored})

    @classmethod
    def from_yaml(cls, path: str | Path) -> BuildConfig:
        import yaml

        path = Path(path)
        if not path.is_file():
            raise DataError(path, "config file does not exist")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise DataError(path, f"not valid YAML: {str(exc).splitlines()[0]}") from None
        if not isinstance(data, dict):
            raise DataError(path, "expected a mapping of build settings")
        data = {k: v for k, v in data.items() if k != "storage"}  # storage options: lidpm_data.storage
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data: dict, path: str | Path | None = None) -> BuildConfig:
        try:
            return cls(**data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "config"
            raise DataError(path, f"invalid build config: {loc}: {err['msg']}") from None

    def sweep(self):
        """The :class:`~lidpm_data.drive.deskew.Sweep` convention of the deskewing."""
        from ..drive.deskew import Sweep

        return Sweep(direction=self.sweep_direction, start_deg=self.sweep_start_deg)

    def visibility(self):
        """The :class:`~lidpm_data.drive.visibility.VisibilityConfig` of the label-free map."""
        from ..drive.visibility import VisibilityConfig

        return VisibilityConfig(window=self.visibility_window, margin=self.visibility_margin,
                                margin_per_m=self.visibility_margin_per_m, min_seen=self.visibility_min_seen)

    def resolve_dynamic(self, has_labels: bool, labels_mark_motion: bool = True) -> str:
        """The map's dynamic-point rule for a sequence with or without labels (``auto`` resolved): labels that
        mark what was moving (SemanticKITTI's 252-259) are enough; labels that only say what can move
        (nuScenes, Waymo) are completed by visibility (``both``)."""
        if self.map_dynamic == "auto":
            return ("labels" if labels_mark_motion else "both") if has_labels else "visibility"
        if self.map_dynamic in ("labels", "both") and not has_labels:
            raise DataError(None, f"map_dynamic: {self.map_dynamic} needs SemanticKITTI labels; this sequence has "
                                  "none (use visibility, or auto)")
        return self.map_dynamic

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.model_dump(), sort_keys=False)
