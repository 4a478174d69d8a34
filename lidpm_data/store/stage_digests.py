"""Stage digests of a build config: what a stage record's ``params`` holds.

A store records, beside each stage's outputs, a digest of the config fields that change that stage; an output
is current only while its digest matches the store's config. :func:`stored_digests` computes the digests
of a config as a store holds it (every field, as :class:`~lidpm_data.store.build_config.BuildConfig` dumps it)
without building the pydantic model, which readers such as ``lidpm-data info`` then never import.
"""

from __future__ import annotations

import hashlib
import json

#: Stages in dependency order (see :mod:`lidpm_data.store.build_config`).
STAGES: tuple[str, ...] = ("raw", "map", "crop", "sample")
#: Every field of :class:`~lidpm_data.store.build_config.BuildConfig` and the stage whose results it changes
#: (None: none; ``tests/test_store.py`` checks this against the model).
FIELD_STAGES: dict[str, str | None] = {
    "kind": None, "static_label_min": "map", "static_label_max": "map", "map_min_range": "map", "map_voxel": "map",
    "map_index_cell": "map", "map_chunk_scans": None, "map_dynamic": "map", "visibility_window": "map",
    "visibility_margin": "map", "visibility_margin_per_m": "map", "visibility_min_seen": "map", "deskew": "map",
    "sweep_direction": "map", "sweep_start_deg": "map", "input_min_range": "crop", "input_max_range": "crop",
    "input_min_z": "crop", "input_static_filter": "crop", "gt_max_range": "crop", "gt_min_z": "crop",
    "viewpoint_voxel": "crop", "n_scan": "sample", "fps_method": "sample", "n_gt": "sample", "n_disc": "sample",
    "disc_radius": "sample", "lidar_height": "sample", "seed": "sample",
}
#: Fields added after the first stores were written, with the value that reproduces what those stores did
#: (every store before the label-free map was built from labels, without deskewing, which ``auto`` still does for
#: them: labelled SemanticKITTI scans are motion-compensated already).
LEGACY_VALUES: dict[str, object] = {"fps_method": "exact", "map_dynamic": "auto", "deskew": "auto",
                                    "visibility_window": 10, "visibility_margin": 0.3,
                                    "visibility_margin_per_m": 0.01, "visibility_min_seen": 1,
                                    "sweep_direction": "file", "sweep_start_deg": None}


def digest_params(params: dict) -> str:
    """The digest of one stage's fields (``{field: value}``). A field added after stores existed is left out
    while it has the value that reproduces the older behaviour, so those stores' records stay current."""
    kept = {k: v for k, v in params.items() if LEGACY_VALUES.get(k, object()) != v}
    return hashlib.blake2b(json.dumps(kept, sort_keys=True).encode(), digest_size=8).hexdigest()


def stored_digests(stored: dict) -> dict[str, str] | None:
    """{stage: digest} of a config exactly as a store of this version holds it (every field, nothing else);
    None otherwise (an older store, missing fields: ``BuildConfig.from_store`` fills them in)."""
    if set(stored) != set(FIELD_STAGES):
        return None
    return {st: digest_params({k: v for k, v in stored.items() if FIELD_STAGES[k] == st}) for st in STAGES}
