"""A seeded mutator of point-cloud files for the reader fuzz tests: small valid files of every format lidpm
reads, and damaged copies of them (truncated, extended, bytes flipped / deleted / repeated, header numbers
and words changed, ASCII values replaced)."""

from __future__ import annotations

import contextlib
import os
import re
import struct
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

#: Format name -> file suffix of the base files.
FORMATS = {"bin": ".bin", "label": ".label", "npy": ".npy", "ply-binary": ".ply", "ply-ascii": ".ply",
           "pcd-binary": ".pcd", "pcd-ascii": ".pcd", "pcd-compressed": ".pcd"}


def base_files(folder: Path, rng: np.random.Generator, n: int = 48) -> dict[str, Path]:
    """One valid file per format (the .ply / .pcd written by open3d, as lidpm writes them)."""
    import open3d as o3d

    from lidpm_data.formats import kitti

    folder.mkdir(parents=True, exist_ok=True)
    xyz = rng.normal(0, 15, (n, 3)).astype(np.float32)
    inten = rng.random(n).astype(np.float32)
    kitti.write_bin(folder / "base.bin", np.c_[xyz, inten])
    out = {"bin": folder / "base.bin"}
    lab = (rng.integers(0, 260, n) | (rng.integers(0, 9, n) << 16)).astype(np.uint32)
    lab.tofile(folder / "base.label")
    out["label"] = folder / "base.label"
    np.save(folder / "base.npy", np.c_[xyz, inten, rng.integers(0, 32, n)].astype(np.float32))
    out["npy"] = folder / "base.npy"
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(xyz)
    pcd.point.intensity = o3d.core.Tensor(inten[:, None])
    pcd.point.ring = o3d.core.Tensor(rng.integers(0, 32, (n, 1)).astype(np.int32))
    pcd.point.label = o3d.core.Tensor(lab.view(np.int32)[:, None])
    for name, suffix, kw in (("ply-binary", ".ply", {}), ("ply-ascii", ".ply", {"write_ascii": True}),
                             ("pcd-binary", ".pcd", {}), ("pcd-ascii", ".pcd", {"write_ascii": True}),
                             ("pcd-compressed", ".pcd", {"compressed": True})):
        path = folder / f"base-{name}{suffix}"
        assert o3d.t.io.write_point_cloud(str(path), pcd, **kw), name
        out[name] = path
    return out


def _header_end(data: bytes) -> int:
    for marker in (b"end_header\n", b"end_header\r\n"):
        at = data.find(marker)
        if at >= 0:
            return at + len(marker)
    at = data.find(b"\nDATA ")
    if at >= 0:
        eol = data.find(b"\n", at + 1)
        return len(data) if eol < 0 else eol + 1
    if data.startswith(b"\x93NUMPY"):
        return min(len(data), 128)
    return 0


_NUMBER = re.compile(rb"-?\d+(\.\d+)?")
_WORDS = [b"float", b"double", b"uchar", b"int", b"list", b"vertex", b"face", b"binary", b"ascii",
          b"binary_compressed", b"binary_big_endian", b"x", b"POINTS", b"WIDTH", b"F", b"U", b"I", b"4", b"8"]
_VALUES = [b"nan", b"inf", b"-inf", b"1e400", b"-1e39", b"abc", b"-", b"", b"1 2", b"0x10", b"1e7", b"4294967296",
           b"-1", b"3.5"]


def mutate(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """One to three random damages of ``data``; (damaged bytes, what was done)."""
    out = bytearray(data)
    done = []
    for _ in range(int(rng.integers(1, 4))):
        head = _header_end(bytes(out))
        kind = str(rng.choice(["truncate", "extend", "flip", "delete", "repeat", "header-number", "header-word",
                               "header-line", "value", "empty-body"]))
        n = len(out)
        if kind == "truncate" and n:
            out = out[:int(rng.integers(0, n))]
        elif kind == "extend":
            out += rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        elif kind == "flip" and n:
            for at in rng.integers(0, n, int(rng.integers(1, 9))):
                out[at] = int(rng.integers(0, 256))
        elif kind == "delete" and n > 1:
            a = int(rng.integers(0, n - 1))
            del out[a:a + int(rng.integers(1, min(64, n - a) + 1))]
        elif kind == "repeat" and n > 1:
            a = int(rng.integers(0, n - 1))
            out[a:a] = out[a:a + int(rng.integers(1, min(64, n - a) + 1))]
        elif kind == "header-number" and head:
            nums = list(_NUMBER.finditer(bytes(out[:head])))
            if nums:
                m = nums[int(rng.integers(0, len(nums)))]
                new = str(rng.choice(["0", "1", "-3", "7", "1000000", "99999999999", str(int(m.group()) + 1
                                      if m.group().lstrip(b"-").isdigit() else 2)])).encode()
                out[m.start():m.end()] = new
        elif kind == "header-word" and head:
            words = list(re.finditer(rb"[A-Za-z_]+", bytes(out[:head])))
            if words:
                m = words[int(rng.integers(0, len(words)))]
                out[m.start():m.end()] = _WORDS[int(rng.integers(0, len(_WORDS)))]
        elif kind == "header-line" and head:
            lines = bytes(out[:head]).split(b"\n")
            k = int(rng.integers(0, len(lines)))
            if rng.random() < 0.5:
                del lines[k]
            else:
                lines.insert(k, lines[int(rng.integers(0, len(lines)))])
            out = bytearray(b"\n".join(lines)) + out[head:]
        elif kind == "value" and head < n:
            body = bytes(out[head:])
            toks = list(re.finditer(rb"[^\s]+", body[:4096]))
            if toks and body[:64].replace(b".", b"").replace(b"-", b"").replace(b" ", b"").replace(
                    b"\n", b"").replace(b"e", b"").isdigit():  # an ASCII body
                m = toks[int(rng.integers(0, len(toks)))]
                out[head + m.start():head + m.end()] = _VALUES[int(rng.integers(0, len(_VALUES)))]
            else:
                continue
        elif kind == "empty-body":
            out = out[:head]
        else:
            continue
        done.append(kind)
    return bytes(out), "+".join(done) or "unchanged"


@contextlib.contextmanager
def fd_output() -> Iterator[list[str]]:
    """Collect everything written to file descriptors 1 and 2 inside the block (C and C++ libraries'
    messages included); the text is in the yielded list once the block ends."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    got: list[str] = []
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield got
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            got.append(tmp.read().decode(errors="replace"))


# ------------------------------------------------------------------------------------------------------ reference
_STRUCT = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h", "ushort": "H",
           "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I", "float": "f", "float32": "f",
           "double": "d", "float64": "d"}
_PCD_STRUCT = {("F", "4"): "f", ("F", "8"): "d", ("U", "1"): "B", ("U", "2"): "H", ("U", "4"): "I", ("U", "8"): "Q",
               ("I", "1"): "b", ("I", "2"): "h", ("I", "4"): "i", ("I", "8"): "q"}


def reference_xyz(data: bytes) -> tuple[str, object]:
    """An independent, slow decoding of a .ply / .pcd file's x, y, z (``struct`` per row, ``float`` per token):
    ("ok", (n, 3) float32), ("invalid", why) or ("unknown", why) for what it does not decode (compressed PCD,
    PLY list properties, odd headers)."""
    try:
        if data.startswith(b"ply"):
            return _reference_ply(data)
        return _reference_pcd(data)
    except (ValueError, IndexError, KeyError, struct.error, UnicodeDecodeError) as exc:
        return "invalid", f"{type(exc).__name__}: {exc}"


def _xyz(rows: list[tuple], names: list[str]) -> tuple[str, object]:
    if not all(c in names for c in "xyz"):
        return "invalid", "no x, y, z"
    idx = [names.index(c) for c in "xyz"]
    arr = np.array([[r[i] for i in idx] for r in rows], dtype=np.float64).reshape(-1, 3)
    with np.errstate(over="ignore", invalid="ignore"):
        return "ok", arr.astype(np.float32)


def _reference_ply(data: bytes) -> tuple[str, object]:
    end = data.index(b"end_header")
    header = data[:end].decode("ascii").split("\n")
    body = data[data.index(b"\n", end) + 1:]
    fmt, elements = None, []
    for line in header[1:]:
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            elements.append([t[1], int(t[2]), []])
        elif t[0] == "property":
            if t[1] == "list":
                return "unknown", "list property"
            elements[-1][2].append((t[2], t[1]))
        else:
            return "invalid", f"header line {line!r}"
    names_before = [e for e in elements[:[e[0] for e in elements].index("vertex")]]
    vertex = next(e for e in elements if e[0] == "vertex")
    names = [p for p, _ in vertex[2]]
    if fmt == "ascii":
        lines = [ln for ln in body.split(b"\n") if ln.strip()]
        skip = sum(e[1] for e in names_before)
        rows = []
        for ln in lines[skip:skip + vertex[1]]:
            toks = ln.split()
            if len(toks) != len(names):
                return "invalid", "line width"
            rows.append(tuple(float(x) for x in toks))
        if len(rows) != vertex[1]:
            return "invalid", "too few lines"
        return _xyz(rows, names)
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        return "invalid", f"format {fmt}"
    e = "<" if fmt == "binary_little_endian" else ">"
    skip = sum(el[1] * struct.calcsize(e + "".join(_STRUCT[t] for _, t in el[2])) for el in names_before)
    row = struct.Struct(e + "".join(_STRUCT[t] for _, t in vertex[2]))
    chunk = body[skip:skip + row.size * vertex[1]]
    if len(chunk) < row.size * vertex[1]:
        return "invalid", "truncated"
    return _xyz(list(row.iter_unpack(chunk)) if row.size else [], names)


def _reference_pcd(data: bytes) -> tuple[str, object]:
    at = data.index(b"DATA ")
    eol = data.index(b"\n", at) if b"\n" in data[at:] else len(data)
    head = {}
    for line in data[:eol].decode("ascii").split("\n"):
        t = line.split()
        if t and not t[0].startswith("#"):
            head[t[0]] = t[1:]
    body = data[eol + 1:]
    mode = head["DATA"][0]
    names, counts = head["FIELDS"], [int(c) for c in head.get("COUNT", ["1"] * len(head["FIELDS"]))]
    n = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head.get("HEIGHT", ["1"])[0])
    if any(c != 1 for c in counts):
        return "unknown", "COUNT > 1"
    if mode == "ascii":
        lines = [ln for ln in body.split(b"\n") if ln.strip()][:n]
        rows = []
        for ln in lines:
            toks = ln.split()
            if len(toks) != len(names):
                return "invalid", "line width"
            rows.append(tuple(float(x) for x in toks))
        if len(rows) != n:
            return "invalid", "too few lines"
        return _xyz(rows, names)
    if mode != "binary":
        return "unknown", f"DATA {mode}"
    row = struct.Struct("<" + "".join(_PCD_STRUCT[(k, s)] for k, s in zip(head["TYPE"], head["SIZE"], strict=True)))
    chunk = body[:row.size * n]
    if len(chunk) < row.size * n:
        return "invalid", "truncated"
    return _xyz(list(row.iter_unpack(chunk)) if row.size else [], names)
