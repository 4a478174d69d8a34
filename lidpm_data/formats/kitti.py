"""SemanticKITTI / KITTI odometry readers and writers.

Layout (any of the three roots is accepted by :func:`find_sequences`)::

    ROOT/                      or ROOT/dataset/            or a single sequence folder SS/
      sequences/SS/
        velodyne/NNNNNN.bin    float32 N x 4 (x, y, z, reflectance), lidar frame, metres
        labels/NNNNNN.label    uint32 N (semantic = low 16 bits, instance = high 16 bits)
        poses.txt              one 3x4 row-major pose per scan (camera-0 frame); with fewer scan files than
                               lines, line k is the pose of scan k
        calib.txt              lines "KEY: 12 floats"; only Tr (velodyne -> camera-0) is used

Lidar-frame poses are ``inv(Tr) @ P @ Tr``; without calib.txt the raw poses are used.
Non-finite coordinates, and coordinates beyond :data:`MAX_COORDINATE`, are refused (a :class:`DataError`
naming the file and the count).
"""

from __future__ import annotations

import os
import posixpath
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..names import normalize_sequence_id  # noqa: F401  (re-exported: kitti.normalize_sequence_id)
from ..storage import RemotePath, as_path, file_size

EXPECTED_TREE = """expected a SemanticKITTI tree:
  ROOT/sequences/SS/velodyne/NNNNNN.bin   (or ROOT/dataset/sequences/..., or the folder SS itself)
  ROOT/sequences/SS/labels/NNNNNN.label   (optional)
  ROOT/sequences/SS/poses.txt, calib.txt  (poses optional for completion, needed for maps)"""

_SEQ_RE = re.compile(r"^\d{2,}$")
_SCAN_RE = re.compile(r"^(\d+)\.bin$")


# ----------------------------------------------------------------------------- readers
def read_bin(path: str | Path, columns: int = 4) -> np.ndarray:
    """A KITTI ``.bin`` as float32 (N, columns). Refuses sizes that are no multiple of the row and NaN/Inf."""
    path = as_path(path)
    data = _read_file(path)
    row = 4 * columns
    if len(data) % row:
        raise DataError(path, f"size {len(data)} bytes is not a multiple of {row} (float32 x {columns} per point)")
    pts = np.frombuffer(data, dtype=np.float32).reshape(-1, columns).copy()
    check_coordinates(path, pts[:, :3])
    return pts


#: Largest coordinate magnitude (m) read: beyond it float32 cannot hold a centimetre, and squared ranges
#: of such points overflow; no lidar scan or map reaches it.
MAX_COORDINATE = 1e8


def check_coordinates(path, xyz: np.ndarray) -> None:
    """A :class:`DataError` naming the file when points have NaN/Inf coordinates or lie beyond
    :data:`MAX_COORDINATE` (a damaged file)."""
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise DataError(path, f"{int(bad.sum())} of {len(xyz)} points have NaN/Inf coordinates")
    far = (np.abs(xyz) > MAX_COORDINATE).any(axis=1)
    if far.any():
        raise DataError(path, f"{int(far.sum())} of {len(xyz)} points lie beyond {MAX_COORDINATE:.0e} m "
                              "(not a lidar cloud: a damaged file?)")


def read_label(path: str | Path, n_points: int | None = None) -> np.ndarray:
    """A ``.label`` file as uint32 (N,); checks the count against the scan when ``n_points`` is given."""
    path = as_path(path)
    data = _read_file(path)
    if len(data) % 4:
        raise DataError(path, f"size {len(data)} bytes is not a multiple of 4 (uint32 per point)")
    lab = np.frombuffer(data, dtype=np.uint32).copy()
    if n_points is not None and len(lab) != n_points:
        raise DataError(path, f"{len(lab)} labels for {n_points} points")
    return lab


def _read_file(path: Path | RemotePath) -> bytes:
    """A file's bytes (local or remote); a :class:`DataError` when it is missing."""
    if isinstance(path, RemotePath):
        return path.read_bytes()
    try:
        return path.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise DataError(path, "file does not exist") from None


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """``calib.txt`` as {key: 4x4 matrix}; 12 floats per line (3x4, row-major)."""
    path = as_path(path)
    out: dict[str, np.ndarray] = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(path, f"line {i}: expected 'KEY: 12 numbers'")
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataError(path, f"line {i} ({key.strip()}): non-numeric value") from None
        if len(vals) != 12:
            raise DataError(path, f"line {i} ({key.strip()}): {len(vals)} numbers, expected 12")
        out[key.strip()] = _pad(vals.reshape(3, 4))
    if "Tr" not in out:
        raise DataError(path, "no 'Tr:' line (velodyne -> camera transform)")
    return out


def read_poses(path: str | Path) -> np.ndarray:
    """``poses.txt`` as (S, 4, 4) float64, in the file's (camera) frame."""
    path = as_path(path)
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise DataError(path, f"line {i}: non-numeric value") from None
        if len(vals) != 12:
            raise DataError(path, f"line {i}: {len(vals)} numbers, expected 12 (a 3x4 pose)")
        rows.append(vals)
    if not rows:
        return np.zeros((0, 4, 4))
    poses = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    if not np.isfinite(poses).all():
        raise DataError(path, "NaN/Inf in poses")
    return np.stack([_pad(p) for p in poses])


def lidar_poses(camera_poses: np.ndarray, tr: np.ndarray | None) -> np.ndarray:
    """Camera-frame poses to lidar-frame poses: ``inv(Tr) @ P @ Tr`` (identity Tr when None)."""
    if tr is None:
        return camera_poses.copy()
    return np.linalg.inv(tr)[None] @ camera_poses @ tr[None]


def camera_poses(lidar_pose: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Inverse of :func:`lidar_poses`: ``Tr @ P_lidar @ inv(Tr)``."""
    return tr[None] @ lidar_pose @ np.linalg.inv(tr)[None]


def _pad(m34: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :4] = m34
    return m


# ----------------------------------------------------------------------------- layout
def find_sequences_dir(root: str | Path) -> tuple[Path, str | None]:
    """Resolve a dataset root (a local path or an fsspec URL). Returns (folder holding the sequence folders,
    single sequence id or None)."""
    root = as_path(root)
    if not root.exists():
        raise DataError(root, f"folder does not exist\n{EXPECTED_TREE}")
    if not root.is_dir():
        raise DataError(root, f"not a folder\n{EXPECTED_TREE}")
    for cand in (root / "sequences", root / "dataset" / "sequences"):
        if cand.is_dir():
            return cand, None
    if (root / "velodyne").is_dir():
        return root.parent, root.name
    raise DataError(root, f"no sequences/, dataset/sequences/ or velodyne/ folder here\n{EXPECTED_TREE}")


def select_sequences(found: list[str], wanted: list[str] | None, where: str | Path | None) -> list[str]:
    """``found`` restricted to ``wanted`` (None = all); a wanted id that is not there is a :class:`DataError`."""
    if wanted is None:
        return list(found)
    wanted = [normalize_sequence_id(s) for s in wanted]
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise DataError(where, f"no sequence {', '.join(missing)} (found: {', '.join(found) or 'none'})")
    return [s for s in found if s in wanted]


def list_sequences(root: str | Path) -> list[str]:
    seq_dir, single = find_sequences_dir(root)
    if single is not None:
        return [single]
    seqs = sorted(p.name for p in seq_dir.iterdir() if p.is_dir() and _SEQ_RE.match(p.name))
    if not seqs:
        raise DataError(seq_dir, f"no two-digit sequence folders\n{EXPECTED_TREE}")
    return seqs


@dataclass
class Sequence:
    """One sequence folder: scan files in natural order, optional labels, lidar-frame poses."""

    path: Path | RemotePath
    sequence: str
    scan_ids: list[str] = field(default_factory=list)
    calib: dict[str, np.ndarray] | None = None
    camera_poses: np.ndarray | None = None
    instantaneous: bool = False  # the source declares its scans taken at one instant (no sweep to undo)

    def __len__(self) -> int:
        return len(self.scan_ids)

    @property
    def tr(self) -> np.ndarray | None:
        return None if self.calib is None else self.calib["Tr"]

    @property
    def poses(self) -> np.ndarray | None:
        """Lidar-frame poses (S, 4, 4), or None when the sequence has no poses.txt."""
        if self.camera_poses is None:
            return None
        return lidar_poses(self.camera_poses, self.tr)

    def scan_path(self, i: int) -> Path | RemotePath:
        return self.path / "velodyne" / f"{self.scan_ids[i]}.bin"

    def label_path(self, i: int) -> Path | RemotePath:
        return self.path / "labels" / f"{self.scan_ids[i]}.label"

    def scan_sizes(self) -> list[int]:
        """Byte size of every scan file (one listing for a remote dataset)."""
        vel = self.path / "velodyne"
        if isinstance(vel, RemotePath):
            sizes = {posixpath.basename(str(e["name"])): int(e.get("size") or 0)
                     for e in vel.fs.ls(vel._path, detail=True)}
            return [sizes.get(f"{sid}.bin", 0) for sid in self.scan_ids]
        return [file_size(self.scan_path(i)) if self.scan_path(i).is_file() else 0 for i in range(len(self))]

    def max_points(self) -> int:
        """The most points any scan file holds (from the file sizes)."""
        return max(self.scan_sizes(), default=16) // 16

    @property
    def has_labels(self) -> bool:
        return (self.path / "labels").is_dir()

    def read_scan(self, i: int) -> np.ndarray:
        return read_bin(self.scan_path(i))

    def read_labels(self, i: int, n_points: int | None = None) -> np.ndarray | None:
        p = self.label_path(i)
        if not p.exists():
            if self.has_labels:
                raise DataError(p, "label file missing (labels/ exists for this sequence)")
            return None
        return read_label(p, n_points)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        pts = self.read_scan(i)
        return pts, self.read_labels(i, len(pts))


def open_sequence(root: str | Path, sequence: str | int | None = None, require_poses: bool = False) -> Sequence:
    """Open one sequence of a dataset (any accepted root layout)."""
    seq_dir, single = find_sequences_dir(root)
    if single is not None:
        seq = single
        if sequence is not None and normalize_sequence_id(sequence) != normalize_sequence_id(single):
            raise DataError(root, f"is sequence {single}, not {sequence}")
    elif sequence is None:
        raise DataError(root, "holds several sequences; name one")
    else:
        seq = normalize_sequence_id(sequence)
    path = seq_dir / seq
    vel = path / "velodyne"
    if not vel.is_dir():
        raise DataError(vel, f"missing velodyne/ folder\n{EXPECTED_TREE}")
    names = [p.name for p in vel.iterdir() if _SCAN_RE.match(p.name)]
    ids = [n[:-4] for n in sorted(names, key=lambda n: int(_SCAN_RE.match(n).group(1)))]
    calib = read_calib(path / "calib.txt") if (path / "calib.txt").is_file() else None
    poses = None
    if (path / "poses.txt").is_file():
        poses = read_poses(path / "poses.txt")
        numbers = [int(i) for i in ids]
        if len(poses) != len(ids) and numbers and max(numbers) < len(poses):
            poses = poses[numbers]  # a subset of the scans: line k of poses.txt is scan k's pose
        elif len(poses) != len(ids):
            raise DataError(path / "poses.txt", f"{len(poses)} poses for {len(ids)} scans in velodyne/")
    elif require_poses:
        raise DataError(path / "poses.txt", "missing (needed to aggregate maps)")
    return Sequence(path=path, sequence=seq, scan_ids=ids, calib=calib, camera_poses=poses)


# ----------------------------------------------------------------------------- writers
# The temporary names the atomic writers here and in pointio use: ``.NAME.tmpPID`` and ``.tmpPID.NAME``.
_TEMPORARY_RE = re.compile(r"^\.(?:.+\.tmp\d+|tmp\d+\..+)$")


def remove_temporaries(folder: str | Path) -> int:
    """Delete the temporary files a killed writer left under ``folder`` (``.NAME.tmpPID``, ``.tmpPID.NAME``);
    return how many. Call it only while holding the folder's writer lock, so no live writer owns them."""
    count = 0
    for path in Path(folder).rglob(".*"):
        if _TEMPORARY_RE.match(path.name) and path.is_file():
            path.unlink(missing_ok=True)
            count += 1
    return count


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:  # e.g. ENOSPC: no temporary file left behind
        tmp.unlink(missing_ok=True)
        raise


def write_bin(path: str | Path, points: np.ndarray) -> None:
    """Write float32 N x 4 (x, y, z, intensity); N x 3 gets a zero intensity column."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4, 5):
        raise ValueError(f"points must be N x 3/4/5, got {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    _atomic_write_bytes(Path(path), np.ascontiguousarray(pts).tobytes())


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write a file atomically (temporary file + rename)."""
    _atomic_write_bytes(Path(path), data)


def write_label(path: str | Path, labels: np.ndarray) -> None:
    _atomic_write_bytes(Path(path), np.ascontiguousarray(labels, dtype=np.uint32).tobytes())


def _fmt_rows(mats: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in m[:3, :4].reshape(-1)) + "\n" for m in mats)


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (S, 4, 4) poses as KITTI 3x4 rows."""
    _atomic_write_bytes(Path(path), _fmt_rows(np.asarray(poses)).encode())


def write_calib(path: str | Path, calib: dict[str, np.ndarray]) -> None:
    lines = "".join(f"{k}: " + _fmt_rows(np.asarray(v)[None]) for k, v in calib.items())
    _atomic_write_bytes(Path(path), lines.encode())


#: KITTI odometry's usual velodyne -> camera-0 transform (sequences 00-02 calib.txt ``Tr``).
KITTI_TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
#: KITTI's camera projection P0 for sequences 00-02 (written for completeness of calib.txt).
KITTI_P0 = np.array(
    [[7.188560e02, 0.0, 6.071928e02, 0.0], [0.0, 7.188560e02, 1.852157e02, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
)


def write_sequence(
    out_root: str | Path,
    sequence: str | int,
    scans: list[np.ndarray],
    labels: list[np.ndarray] | None = None,
    lidar_pose: np.ndarray | None = None,
    tr: np.ndarray | None = KITTI_TR,
) -> Path:
    """Write a whole SemanticKITTI sequence under ``out_root/sequences/SS``. Poses are given in the lidar
    frame and stored in KITTI's camera convention (``Tr @ P @ inv(Tr)``) so readers get them back."""
    seq = normalize_sequence_id(sequence)
    path = Path(out_root) / "sequences" / seq
    for i, pts in enumerate(scans):
        write_bin(path / "velodyne" / f"{i:06d}.bin", pts)
        if labels is not None:
            write_label(path / "labels" / f"{i:06d}.label", labels[i])
    if lidar_pose is not None:
        if tr is not None:
            write_calib(path / "calib.txt", {"P0": KITTI_P0, "Tr": tr})
            write_poses(path / "poses.txt", camera_poses(lidar_pose, tr))
        else:
            write_poses(path / "poses.txt", lidar_pose)
    return path
