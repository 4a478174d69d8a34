"""SemanticKITTI / KITTI odometry trees as drives (the layout in :mod:`lidpm_data.formats.kitti`).

Each ``sequences/SS`` folder is a drive: ``velodyne/NNNNNN.bin`` scans, optional ``labels/`` (SemanticKITTI ids,
moving classes 252-259: the labels mark motion), optional ``poses.txt`` (camera-0 frame; the lidar poses are
``inv(Tr) @ P @ Tr`` with ``calib.txt``'s Tr). No per-point times: a synthetic world written without ``--sweep``
declares its scans instantaneous in ``synth/config.json``; anything else is judged from its scans (``deskew:
auto``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from ..errors import DataError
from ..formats import kitti
from ..storage import as_path
from .base import Dataset, Drive, DriveInfo, Scan

NAME = "semantickitti"


def detect(root) -> bool:
    """A SemanticKITTI layout: ``sequences/``, ``dataset/sequences/`` or a sequence folder with ``velodyne/``."""
    root = as_path(root)
    return root.is_dir() and any((root / d).is_dir() for d in ("sequences", "dataset/sequences", "velodyne"))


def declared_instantaneous(sequence_dir) -> bool | None:
    """What a synthetic sequence's ``synth/config.json`` declares: True for a world written without ``--sweep``
    (its scans were taken at one instant), False for a swept one, None when there is no such file (any
    location: local or remote)."""
    cfg = sequence_dir / "synth" / "config.json"
    try:
        if not cfg.is_file():
            return None
        return not json.loads(cfg.read_text()).get("config", {}).get("sweep", False)
    except (OSError, ValueError, AttributeError):
        return None


@dataclass
class KittiDrive(Drive):
    """One SemanticKITTI sequence."""

    labelled: bool = False

    def read(self, i: int) -> Scan:
        pts = kitti.read_bin(self.sources[i])
        labels = None
        if self.labelled:
            path = self.path / "labels" / f"{self.scan_ids[i]}.label"
            try:
                labels = kitti.read_label(path, len(pts))
            except DataError as exc:
                if exc.problem == "file does not exist":
                    raise DataError(path, "label file missing (labels/ exists for this sequence)") from None
                raise
        return Scan(pts[:, :3], pts[:, 3], labels=labels)

    def point_bound(self) -> int:
        return kitti.Sequence(self.path, self.sequence, self.scan_ids).max_points()


def open_drive(seq: kitti.Sequence) -> KittiDrive:
    """The drive of an opened :class:`~lidpm_data.formats.kitti.Sequence`."""
    inst = declared_instantaneous(seq.path)
    has_poses = seq.camera_poses is not None
    pose_how = ("dataset (poses.txt, inv(Tr) @ P @ Tr)" if seq.tr is not None else "dataset (poses.txt, no calib.txt)"
                ) if has_poses else "none (no poses.txt)"
    notes = () if inst is None else (f"synth/config.json declares the scans {'instantaneous' if inst else 'swept'}",)
    info = DriveInfo(reader=NAME, name=str(seq.path.name), pose_source=pose_how,
                     time_source="instantaneous" if inst else "none", ring_source="recovered",
                     label_source="dataset (SemanticKITTI labels/)" if seq.has_labels else "none",
                     labels_mark_motion=True, notes=notes)
    return KittiDrive(sequence=seq.sequence, scan_ids=list(seq.scan_ids), info=info, path=seq.path,
                      pose_array=seq.poses, calib_tr=seq.tr,
                      sources=[seq.scan_path(i) for i in range(len(seq))], labelled=seq.has_labels)


def open_dataset(root, sequences: list[str] | None = None) -> Dataset:
    root = as_path(root)
    found = kitti.select_sequences(kitti.list_sequences(root), sequences, root)
    return Dataset(NAME, root, {s: open_drive(kitti.open_sequence(root, s)) for s in found})
