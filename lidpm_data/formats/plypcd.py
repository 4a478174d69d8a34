"""Decoders of the PLY (ascii, binary little / big endian) and PCD (ascii, binary, binary_compressed) point
files, in numpy.

Each decoder checks the whole file against its header before it returns anything: a header line it does not
know, fields whose declarations disagree, a truncated data section, a data line with the wrong number of
values or a value that is not a number, compressed data that does not unpack to the announced size — each is
one :class:`~lidpm_data.errors.DataError` naming the file and the problem. What a decoder returns is exactly
what the file encodes (no zeros for missing points, no library messages on the terminal): ``{property name:
(n,) or (n, count) array}`` of the vertex element (PLY) or of the points (PCD).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError

#: Largest header read (a file without its end marker in the first 64 KB is not a PLY / PCD file).
MAX_HEADER = 1 << 16
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_PCD_KINDS = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
#: Most points a header may announce (a bigger count is a damaged header, not a lidar file).
MAX_POINTS = 1 << 31
#: Most values one PCD field may hold per point (its COUNT; descriptors such as FPFH hold 33, VFH 308).
MAX_COUNT = 4096


def _header_lines(path: Path, data: bytes, end: bytes, kind: str) -> tuple[list[str], int]:
    """(header lines, byte offset of the data): the lines up to and including the one holding ``end``."""
    head = data[:MAX_HEADER]
    at = head.find(end)
    if at < 0:
        raise DataError(path, f"not a {kind} file (no {end.decode().strip()!r} line in the first "
                              f"{MAX_HEADER // 1024} KB)")
    eol = data.find(b"\n", at)
    offset = len(data) if eol < 0 else eol + 1
    try:
        text = data[:offset].decode("ascii")
    except UnicodeDecodeError:
        raise DataError(path, f"{kind} header holds bytes that are not ASCII text") from None
    return text.splitlines(), offset


def _count(path: Path, text: str, what: str) -> int:
    if not text.isdigit() or int(text) > MAX_POINTS:
        raise DataError(path, f"{what}: {text!r} is not a count of points")
    return int(text)


def _ascii_rows(path: Path, body: bytes, skip: int, n: int, width: int, kind: str) -> np.ndarray:
    """(n, width) float64 of the ``n`` data lines after the first ``skip`` ones (numpy's C text reader)."""
    import io
    import warnings

    if n == 0:
        return np.zeros((0, width))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below as truncation
            values = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, comments=None, skiprows=skip,
                                max_rows=n)
    except ValueError as exc:
        raise DataError(path, f"{kind} data: {str(exc).split(';')[0].splitlines()[0]}") from None
    if len(values) < n:
        raise DataError(path, f"truncated: the {kind} header announces {n} data lines, the file holds "
                              f"{len(values)}")
    if values.shape[1] != width:
        raise DataError(path, f"{kind} data lines hold {values.shape[1]} values, the header declares {width}")
    return values


def _cast(path: Path, values: np.ndarray, code: str, name: str) -> np.ndarray:
    """ASCII values of one property in its declared type (integers must be whole and in range)."""
    dt = np.dtype(code)
    if dt.kind in "iu":
        info = np.iinfo(dt)
        finite = np.isfinite(values)
        if not finite.all() or (values != np.round(values)).any() or values.min(initial=0) < info.min or \
                values.max(initial=0) > info.max:
            raise DataError(path, f"property {name!r} ({dt.name}) holds values that are not {dt.name} integers")
        return values.astype(dt)
    with np.errstate(over="ignore", invalid="ignore"):
        return values.astype(dt)


# ------------------------------------------------------------------------------------------------------ PLY
def _ply_layout(path: Path, data: bytes):
    """(format, [(element name, count, [(property, type code) or (property, None) for lists])], data offset)."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise DataError(path, "not a PLY file (no 'ply' magic line)")
    lines, offset = _header_lines(path, data, b"end_header", "PLY")
    fmt, elements = None, []
    for ln in lines[1:]:
        tok = ln.split()
        if not tok or tok[0] in ("comment", "obj_info", "end_header"):
            continue
        if tok[0] == "format" and len(tok) == 3 and fmt is None:
            if tok[1] not in _PLY_FORMATS or tok[2] != "1.0":
                raise DataError(path, f"PLY header: unknown format {' '.join(tok[1:])!r}")
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            elements.append((tok[1], _count(path, tok[2], f"PLY element {tok[1]!r}"), []))
        elif tok[0] == "property" and elements and len(tok) == 3 and tok[1] in _PLY_TYPES:
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        elif tok[0] == "property" and elements and len(tok) == 5 and tok[1] == "list" and \
                tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES:
            elements[-1][2].append((tok[4], None))
        else:
            raise DataError(path, f"PLY header: unknown line {ln.strip()[:60]!r}")
    if fmt is None:
        raise DataError(path, "PLY header without a format line")
    if not any(e[0] == "vertex" for e in elements):
        raise DataError(path, "PLY header without a vertex element")
    for name, _, props in elements:
        names = [p for p, _ in props]
        if len(set(names)) != len(names):
            raise DataError(path, f"PLY element {name!r} declares a property twice")
    return fmt, elements, offset


def decode_ply(path: str | Path, data: bytes) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file (see the module docstring)."""
    # ``path`` (a local or remote one) names the file in messages
    fmt, elements, offset = _ply_layout(path, data)
    k = next(i for i, e in enumerate(elements) if e[0] == "vertex")
    _, n, props = elements[k]
    if any(code is None for _, code in props):
        raise DataError(path, "PLY vertex element with list properties: not a point cloud file")
    if fmt == "ascii":
        skip = sum(e[1] for e in elements[:k])
        values = _ascii_rows(path, data[offset:], skip, n, len(props), "PLY")
        return {name: _cast(path, values[:, j], code, name) for j, (name, code) in enumerate(props)}
    if any(code is None for e in elements[:k] for _, code in e[2]):
        raise DataError(path, "binary PLY with list properties before the vertices: not supported")
    end = _PLY_FORMATS[fmt]
    skip = sum(e[1] * sum(np.dtype(code).itemsize for _, code in e[2]) for e in elements[:k])
    dtype = np.dtype([(name, end + code) for name, code in props])
    need = offset + skip + n * dtype.itemsize
    if len(data) < need:
        raise DataError(path, f"truncated: the PLY header announces {n} points ({n * dtype.itemsize} bytes of "
                              f"vertex data), the file holds {max(0, len(data) - offset - skip)}")
    rows = np.frombuffer(data, dtype=dtype, count=n, offset=offset + skip)
    return {name: rows[name].astype(rows[name].dtype.newbyteorder("="), copy=True) for name in dtype.names}


def ply_points(path: str | Path, data: bytes) -> int:
    """The vertex count a PLY header announces (the header alone is checked)."""
    fmt, elements, _ = _ply_layout(path, data)
    return next(e[1] for e in elements if e[0] == "vertex")


# ------------------------------------------------------------------------------------------------------ PCD
def _pcd_header(path: Path, data: bytes) -> tuple[dict[str, list[str]], int]:
    """({header key: its values}, byte offset of the data)."""
    at = data[:MAX_HEADER].find(b"DATA ")
    if at < 0 or (at > 0 and data[at - 1:at] != b"\n"):
        raise DataError(path, "not a PCD file (no DATA line in the header)")
    lines, offset = _header_lines(path, data, b"DATA ", "PCD")
    fields: dict[str, list[str]] = {}
    for ln in lines:
        tok = ln.split()
        if not tok or tok[0].startswith("#"):
            continue
        key = tok[0].upper()
        if key not in ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS",
                       "DATA") or key in fields:
            raise DataError(path, f"PCD header: unknown or repeated line {ln.strip()[:60]!r}")
        fields[key] = tok[1:]
    return fields, offset


#: A PCD header's VIEWPOINT when it has none (tx ty tz qw qx qy qz: no translation, no rotation).
IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def pcd_viewpoint(path: str | Path, data: bytes) -> tuple[float, ...]:
    """The VIEWPOINT a PCD header declares, ``(tx, ty, tz, qw, qx, qy, qz)`` (:data:`IDENTITY_VIEWPOINT` when it
    has no such line); a line that is not seven finite numbers with a non-zero quaternion is a
    :class:`DataError` naming the file. Only the header is read (``data`` may end after it); ``path`` (local or
    remote) names the file in messages."""
    fields, _ = _pcd_header(path, data)
    if "VIEWPOINT" not in fields:
        return IDENTITY_VIEWPOINT
    text = " ".join(fields["VIEWPOINT"])
    try:
        values = tuple(float(v) for v in fields["VIEWPOINT"])
    except ValueError:
        values = ()
    if len(values) != 7 or not all(np.isfinite(values)) or not any(values[3:]):
        raise DataError(path, f"PCD VIEWPOINT {text[:80]!r}: expected tx ty tz qw qx qy qz (seven finite numbers, "
                              "a non-zero quaternion)")
    return values


def _pcd_layout(path: Path, data: bytes):
    """(mode, point count, [(field, type code, count)], data offset)."""
    fields, offset = _pcd_header(path, data)
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if not fields.get(key):
            raise DataError(path, f"PCD header without a {key} line")
    names, sizes, types = fields["FIELDS"], fields["SIZE"], fields["TYPE"]
    counts = fields.get("COUNT", ["1"] * len(names))
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise DataError(path, f"PCD header: {len(names)} FIELDS, {len(sizes)} SIZE, {len(types)} TYPE and "
                              f"{len(counts)} COUNT values")
    layout = []
    for k, (name, size, kind, count) in enumerate(zip(names, sizes, types, counts, strict=True)):
        if not (size.isdigit() and count.isdigit() and 1 <= int(count) <= MAX_COUNT) or \
                (kind, int(size)) not in _PCD_KINDS:
            raise DataError(path, f"PCD field {name!r}: unknown TYPE {kind} / SIZE {size} / COUNT {count}")
        layout.append((name if name != "_" else f"_pad{k}", _PCD_KINDS[(kind, int(size))], int(count)))
    if len({n for n, _, _ in layout}) != len(layout):
        raise DataError(path, "PCD header declares a field twice")
    width = _count(path, (fields.get("WIDTH") or ["?"])[0], "PCD WIDTH")
    height = _count(path, (fields.get("HEIGHT") or ["1"])[0], "PCD HEIGHT")
    n = _count(path, fields["POINTS"][0], "PCD POINTS") if fields.get("POINTS") else width * height
    if n != width * height:
        raise DataError(path, f"PCD header: POINTS {n} is not WIDTH x HEIGHT = {width * height}")
    mode = fields["DATA"][0].lower()
    if mode not in ("ascii", "binary", "binary_compressed"):
        raise DataError(path, f"PCD DATA {mode!r}: expected ascii, binary or binary_compressed")
    return mode, n, layout, offset


def decode_pcd(path: str | Path, data: bytes) -> dict[str, np.ndarray]:
    """The fields of a PCD file (see the module docstring)."""
    import struct

    # ``path`` (a local or remote one) names the file in messages
    mode, n, layout, offset = _pcd_layout(path, data)
    dtype = np.dtype([(name, "<" + code, (count,)) if count > 1 else (name, "<" + code)
                      for name, code, count in layout])
    if mode == "ascii":
        width = sum(c for _, _, c in layout)
        values = _ascii_rows(path, data[offset:], 0, n, width, "PCD")
        out, j = {}, 0
        for name, code, count in layout:
            col = _cast(path, values[:, j:j + count], code, name)
            out[name] = col[:, 0] if count == 1 else col
            j += count
        return out
    if mode == "binary":
        if len(data) - offset < n * dtype.itemsize:
            raise DataError(path, f"truncated: the PCD header announces {n} points ({n * dtype.itemsize} bytes), "
                                  f"the file holds {len(data) - offset} bytes")
        rows = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
        return {name: np.array(rows[name]) for name in dtype.names}
    if len(data) - offset < 8:
        raise DataError(path, "truncated: no compressed-size words after the PCD header")
    packed, unpacked = struct.unpack("<II", data[offset:offset + 8])
    if len(data) - offset - 8 < packed or unpacked != n * dtype.itemsize:
        raise DataError(path, f"truncated or inconsistent compressed PCD data ({len(data) - offset - 8} of "
                              f"{packed} bytes, {unpacked} unpacked for {n} points of {dtype.itemsize} bytes)")
    raw = lzf_decompress(path, data[offset + 8:offset + 8 + packed], unpacked)
    out, at = {}, 0  # binary_compressed stores the fields one after another (all x, then all y, ...)
    for name, code, count in layout:
        size = n * count * np.dtype(code).itemsize
        col = np.frombuffer(raw, dtype="<" + code, count=n * count, offset=at).astype(code)
        out[name] = col if count == 1 else col.reshape(n, count)
        at += size
    return out


def pcd_points(path: str | Path, data: bytes) -> int:
    """The point count a PCD header announces (the header alone is checked)."""
    return _pcd_layout(path, data)[1]


def lzf_decompress(path: Path, src: bytes, size: int) -> bytes:
    """LZF (liblzf's format, what PCD's binary_compressed uses): a control byte below 32 starts a run of
    ctrl + 1 literal bytes; above, a back reference of length (ctrl >> 5) + 2 (7: plus the next byte) at
    distance ((ctrl & 31) << 8 | next byte) + 1. A stream that does not unpack to exactly ``size`` bytes is
    refused."""
    out = bytearray()
    i, n = 0, len(src)
    bad = DataError(path, "compressed PCD data is damaged (the LZF stream does not unpack to the announced size)")
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n or len(out) + run > size:
                raise bad
            out += src[i:i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise bad
            length += src[i]
            i += 1
        if i >= n:
            raise bad
        back = ((ctrl & 31) << 8 | src[i]) + 1
        i += 1
        length += 2
        start = len(out) - back
        if start < 0 or len(out) + length > size:
            raise bad
        if back >= length:
            out += out[start:start + length]
        else:  # overlapping: the run repeats the last ``back`` bytes
            chunk = out[start:]
            out += (chunk * (length // back + 1))[:length]
    if len(out) != size:
        raise bad
    return bytes(out)
