"""Runs (completions, their fused scenes and sequence scenes) and resampled sets (new sensors): per-scan groups
written whole before their record, read back by name, sequence and scan.

:class:`Runs` is that part of :class:`~lidpm_data.store.Store`."""

from __future__ import annotations

from ..errors import DataError
from ..lazy import LazyModule
from ..names import scan_name
from .arrays import codec
from .layout import RUN_STAGES, check_run_name

np = LazyModule("numpy")  # imported on first use: info reads JSON only


class Runs:
    """Part of :class:`~lidpm_data.store.Store`: create, write, list and read runs, fused scenes, scenes and
    resampled sets."""

    def run_names(self) -> list[str]:
        return self._child_groups("runs")

    def run_config(self, name: str) -> dict:
        if name not in self.run_names():
            raise DataError(self.path, f"no run named {name!r} (runs: {', '.join(self.run_names()) or 'none'})")
        return dict(self.loc.read_json(f"runs/{name}/zarr.json").get("attributes", {}).get("config", {}))

    def run_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every completed scan of run ``name``."""
        self.run_config(name)
        return self._keys_with("runs", name, "run")

    def read_run(self, name: str, seq: str, i: int, stage: str = "final") -> np.ndarray:
        """A completed cloud (K, 3) of run ``name``. ``stage``: ``final`` (what the run delivers: the refined
        cloud when the run was refined, else the diffusion output), ``diffusion`` (the post-processed diffusion
        output, also kept beside a refined cloud) or ``refined`` (an error for a run without refinement)."""
        if stage not in RUN_STAGES:
            raise DataError(self.path, f"run stage {stage!r}: use one of {', '.join(RUN_STAGES)}")
        seq, i = self._check_scan(seq, i)
        rel = f"runs/{name}/{seq}/{scan_name(i)}"
        attrs = self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no completed scan {seq}/{scan_name(i)}")
        kept = attrs.get("stage", "diffusion")  # runs without refinement hold the diffusion output only
        if stage in ("final", kept):
            return np.asarray(self._array(rel)[:], dtype=np.float32)
        if stage == "diffusion":  # kept == "refined": the diffusion output sits beside it
            return np.asarray(self._array(f"{rel}.diffusion")[:], dtype=np.float32)
        raise DataError(self.path, f"run {name!r} has no refined cloud for {seq}/{scan_name(i)} (it was completed "
                                   "without refinement, --refine none); use stage 'diffusion'")

    def run_attrs(self, name: str, seq: str, i: int) -> dict:
        seq, i = self._check_scan(seq, i)
        return dict(self._set_records("runs", name, seq).get(scan_name(i), {}).get("run", {}))

    def create_run(self, name: str, config: dict | None = None) -> None:
        """Create run ``name`` (or update its config; its scans stay)."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        self._drop_consolidated()
        g = zarr.open_group(self._zstore_rw(), path=f"runs/{name}", mode="a")
        if config is not None:
            g.update_attributes({"config": config})

    def write_run(self, name: str, seq: str, i: int, points: np.ndarray, attrs: dict | None = None,
                  diffusion: np.ndarray | None = None, flush: bool = True) -> None:
        """Store one completed cloud (K, 3) float32; listed only once fully written (the scan's record, which
        loses its fused scene and scene until they are written again). ``diffusion``: the diffusion output that
        ``points`` refines (kept beside it, written first; ``read_run(..., stage='diffusion')``), which marks
        ``points`` as a refined cloud. ``flush=False``: the record waits for :meth:`flush_records`."""
        self._require_writable()
        seq, i = self._check_scan(seq, i)
        clouds = [points] if diffusion is None else [points, diffusion]
        clouds = [np.ascontiguousarray(c, dtype=np.float32) for c in clouds]
        for c in clouds:
            if c.ndim != 2 or c.shape[1] != 3:
                raise DataError(None, f"run points must be (K, 3), got {c.shape}")
        if name not in self.run_names():
            self.create_run(name, {})
        rel = f"runs/{name}/{seq}/{scan_name(i)}"
        self._begin_part("runs", name, seq, i, "run")  # the record goes first
        self.loc.remove(f"{rel}/zarr.json")  # then the done mark
        extra = {}
        if diffusion is not None:
            self._write_run_array(f"{rel}.diffusion", clouds[1])
            extra = {"stage": "refined"}
        arr = self._write_run_array(rel, clouds[0])
        arr.update_attributes({**(attrs or {}), **extra, "done": True})
        self._end_part("runs", name, seq, i, "run", {**(attrs or {}), **extra}, flush)  # last: listed only now

    def _write_run_array(self, rel: str, pts: np.ndarray):
        self._arrays.pop(rel, None)
        arr = self._root.create_array(rel, shape=pts.shape, dtype=np.float32, chunks=(max(1, len(pts)), 3),
                                      compressors=[codec("float")], overwrite=True)
        arr[...] = pts
        return arr

    def fused_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every fused scene stored for run ``name`` (none for runs made before fusion)."""
        return self._keys_with("runs", name, "fused")

    def read_fused(self, name: str, seq: str, i: int) -> tuple[dict[str, np.ndarray], dict]:
        """``({"points", "labels"?, "intensity"?}, attrs)`` of the fused scene of run ``name``'s scan;
        ``attrs["observed"]`` rows come first and are the raw scan's."""
        return self._read_scan_group("fused", "fused scene", name, seq, i, ("points", "labels", "intensity"))

    def write_fused(self, name: str, seq: str, i: int, points: np.ndarray, labels: np.ndarray | None,
                    intensity: np.ndarray | None, attrs: dict, flush: bool = True) -> None:
        """The fused scene of run ``name``'s scan; listed only once fully written (record last)."""
        self._write_scan_group("fused", name, seq, i, "points", points, labels, intensity, attrs, flush)

    def _read_scan_group(self, kind: str, what: str, name: str, seq: str, i: int, parts: tuple[str, ...]
                         ) -> tuple[dict[str, np.ndarray], dict]:
        """The arrays ``parts`` (those present) of the per-scan group ``KIND/NAME/SS/NNNNNN`` and its attributes."""
        seq, i = self._check_scan(seq, i)
        rel = f"{kind}/{name}/{seq}/{scan_name(i)}"
        attrs = self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no {what} {seq}/{scan_name(i)}")
        out = {k: self._group_array(rel, k) for k in parts}
        return {k: v for k, v in out.items() if v is not None}, {k: v for k, v in attrs.items() if k != "done"}

    def _write_scan_group(self, kind: str, name: str, seq: str, i: int, key: str, points: np.ndarray,
                          labels: np.ndarray | None, intensity: np.ndarray | None, attrs: dict,
                          flush: bool = True) -> None:
        """Points (as ``key``), labels and intensity of one scan under ``KIND/NAME/SS/NNNNNN`` (record last)."""
        import zarr

        self._require_writable()
        seq, i = self._check_scan(seq, i)
        part = {"fused": "fused", "scenes": "scene"}[kind]
        self._begin_part("runs", name, seq, i, part)
        if not self.loc.isfile(f"{kind}/{name}/{seq}/zarr.json"):
            self._drop_consolidated()
            zarr.open_group(self._zstore_rw(), path=f"{kind}/{name}/{seq}", mode="a")
        arrays = {key: (np.asarray(points, np.float32).reshape(-1, 3), "float")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        if intensity is not None:
            arrays["intensity"] = (np.asarray(intensity, np.float32), "float")
        self._write_group(f"{kind}/{name}/{seq}/{scan_name(i)}", arrays, attrs)
        self._end_part("runs", name, seq, i, part, dict(attrs), flush)

    # ------------------------------------------------------------------ sequence scenes of a run
    def scene_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every scene stored for run ``name``."""
        return self._keys_with("runs", name, "scene")

    def read_scene(self, name: str, seq: str, i: int) -> tuple[dict[str, np.ndarray], dict]:
        """``({"completed": (K, 3), "labels"?, "intensity"?}, attrs)``: the completed points run ``name``'s scan
        adds to its sequence scene (the scan and the map part are the store's own), and the scene's counts and
        settings (``lidpm_data.drive.scene``)."""
        return self._read_scan_group("scenes", "scene", name, seq, i, ("completed", "labels", "intensity"))

    def write_scene(self, name: str, seq: str, i: int, completed: np.ndarray, labels: np.ndarray | None,
                    intensity: np.ndarray | None, attrs: dict, flush: bool = True) -> None:
        """The completed part of run ``name``'s scan's scene; listed only once fully written (record last)."""
        self._write_scan_group("scenes", name, seq, i, "completed", completed, labels, intensity, attrs, flush)

    # ------------------------------------------------------------------ resampled scans (new sensors)
    def resampled_names(self) -> list[str]:
        return self._child_groups("resampled")

    def resampled_config(self, name: str) -> dict:
        if name not in self.resampled_names():
            raise DataError(self.path, f"no resampled set named {name!r} "
                                       f"(sets: {', '.join(self.resampled_names()) or 'none'})")
        return dict(self.loc.read_json(f"resampled/{name}/zarr.json").get("attributes", {}).get("config", {}))

    def resampled_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every finished scan of resampled set ``name``."""
        self.resampled_config(name)
        return self._keys_with("resampled", name, "scan")

    def resampled_scans(self, name: str) -> dict[tuple[str, int], dict]:
        """{(sequence, scan): the scan's attrs (origin, points; rings and labels since records)} of every
        finished scan of resampled set ``name``."""
        return {k: rec["scan"] for k, rec in self.set_scans("resampled", name).items() if "scan" in rec}

    def read_resampled(self, name: str, seq: str, i: int) -> dict[str, np.ndarray]:
        """``{"points": (N, 4) f32 x, y, z, intensity (new sensor frame), "ring": (N,) u8, "labels": (N,) u32}``
        (``labels`` only when the source had them)."""
        seq, i = self._check_scan(seq, i)
        rel = f"resampled/{name}/{seq}/{scan_name(i)}"
        if not self.loc.read_json(f"{rel}/zarr.json").get("attributes", {}).get("done"):
            raise DataError(self.path, f"resampled set {name!r} has no finished scan {seq}/{scan_name(i)}")
        out = {k: self._group_array(rel, k) for k in ("points", "ring", "labels", "source")}
        return {k: v for k, v in out.items() if v is not None}

    def create_resampled(self, name: str, config: dict, overwrite: bool = False) -> None:
        """Create the (empty) resampled set ``name`` with its settings; an existing one needs ``overwrite``."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        if name in self.resampled_names() or self.loc.exists(f"resampled/{name}"):
            if not overwrite:
                raise DataError(self.path, f"resampled set {name!r} exists; pass --overwrite to replace it")
            self._remove_group(f"resampled/{name}")
            self._drop_sets("resampled", name)
        self._drop_consolidated()
        zarr.create_group(self._zstore_rw(), path=f"resampled/{name}", attributes={"config": config})

    def remove_resampled(self, name: str) -> None:
        self._require_writable()
        self._remove_group(f"resampled/{name}")
        self._drop_sets("resampled", name)

    def write_resampled(self, name: str, seq: str, i: int, points: np.ndarray, ring: np.ndarray,
                        labels: np.ndarray | None, attrs: dict | None = None, source: np.ndarray | None = None,
                        flush: bool = True) -> None:
        """One resampled scan of set ``name``; listed only once fully written (record last). ``source``: where
        each point came from when a scene was resimulated (0 observed, 1 map, 2 completed)."""
        self._require_writable()
        seq, i = self._check_scan(seq, i)
        self._begin_part("resampled", name, seq, i, "scan")  # also writes the sequence's group, its records
        arrays = {"points": (np.asarray(points, np.float32), "float"), "ring": (np.asarray(ring, np.uint8), "int")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        if source is not None:
            arrays["source"] = (np.asarray(source, np.uint8), "int")
        self._write_group(f"resampled/{name}/{seq}/{scan_name(i)}", arrays, attrs or {})
        self._end_part("resampled", name, seq, i, "scan", dict(attrs or {}), flush)
