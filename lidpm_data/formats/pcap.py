"""UDP datagrams of a classic libpcap capture (numpy-free, standard library only).

Reads the classic ``.pcap`` format (not pcapng): the 24-byte global header in either byte order, with
microsecond (``a1b2c3d4``) or nanosecond (``a1b23c4d``) timestamps, then one 16-byte record header and the
captured bytes per packet. Link layers: Ethernet II (with optional 802.1Q / 802.1ad VLAN tags), Linux cooked
capture (SLL) and raw IPv4. IPv4 datagrams larger than the link's MTU arrive as fragments (Ouster lidar packets
do): they are reassembled by (source, destination, protocol, identification), and the datagram is given once
its last missing piece arrives. Only UDP over IPv4 is returned; everything else is skipped.

Every :class:`Datagram` says which byte range of the file its records span (``first`` .. ``end``), so a caller
can index a capture once and later re-read only a part of it (:func:`datagrams` with ``start`` / ``stop``).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

from ..errors import DataError

GLOBAL_HEADER = 24
RECORD_HEADER = 16
#: magic number -> (struct byte order, timestamp fraction unit in seconds)
MAGICS = {b"\xd4\xc3\xb2\xa1": ("<", 1e-6), b"\xa1\xb2\xc3\xd4": (">", 1e-6),
          b"\x4d\x3c\xb2\xa1": ("<", 1e-9), b"\xa1\xb2\x3c\x4d": (">", 1e-9)}
LINK_ETHERNET, LINK_RAW, LINK_RAW_IPV4, LINK_SLL = 1, 101, 228, 113
#: a record larger than this is a corrupt header, not a packet (bytes)
MAX_RECORD = 1 << 18


@dataclass(frozen=True)
class Datagram:
    """One UDP datagram: addresses, ports, payload, capture time (s) of its last record, and the byte range
    ``first`` .. ``end`` of the records holding it in the file (its first fragment's record .. after its last)."""

    src: bytes  # 4-byte IPv4 address
    dst: bytes
    src_port: int
    dst_port: int
    payload: bytes
    time: float
    first: int
    end: int


@dataclass(frozen=True)
class Header:
    order: str  # "<" or ">"
    unit: float  # seconds per timestamp fraction
    link: int


def read_header(f: BinaryIO, where) -> Header:
    """The global header of a capture (a :class:`DataError` naming ``where`` when it is not a classic pcap)."""
    head = f.read(GLOBAL_HEADER)
    if len(head) < GLOBAL_HEADER:
        raise DataError(where, f"not a pcap capture ({len(head)} bytes, shorter than its 24-byte header)")
    magic = MAGICS.get(head[:4])
    if magic is None:
        if head[:4] == b"\x0a\x0d\x0d\x0a":
            raise DataError(where, "a pcapng capture: save it as classic pcap (editcap -F pcap IN OUT)")
        raise DataError(where, f"not a pcap capture (magic {head[:4].hex()})")
    order, unit = magic
    link = struct.unpack(order + "I", head[20:24])[0] & 0x0FFFFFFF
    if link not in (LINK_ETHERNET, LINK_RAW, LINK_RAW_IPV4, LINK_SLL):
        raise DataError(where, f"pcap link type {link} is not Ethernet, Linux cooked or raw IP")
    return Header(order, unit, link)


def _ip_offset(frame: bytes, link: int) -> int | None:
    """Where the IPv4 header starts in a captured frame, or None when the frame carries no IPv4."""
    if link in (LINK_RAW, LINK_RAW_IPV4):
        return 0 if frame[:1] and frame[0] >> 4 == 4 else None
    if link == LINK_SLL:
        if len(frame) < 16:
            return None
        kind, at = frame[14:16], 16
    else:
        if len(frame) < 14:
            return None
        kind, at = frame[12:14], 14
        while kind in (b"\x81\x00", b"\x88\xa8", b"\x91\x00") and len(frame) >= at + 4:  # VLAN tags
            kind, at = frame[at + 2:at + 4], at + 4
    return at if kind == b"\x08\x00" else None


def records(f: BinaryIO, header: Header, where, start: int, stop: int | None) -> Iterator[tuple[int, float, bytes]]:
    """(file offset, capture time s, captured bytes) of every record from byte ``start`` up to ``stop`` (None:
    the end of the file). A record cut short by the end of the file is a :class:`DataError` (truncated)."""
    f.seek(start)
    at, fmt = start, header.order + "IIII"
    while stop is None or at < stop:
        head = f.read(RECORD_HEADER)
        if not head:
            return
        if len(head) < RECORD_HEADER:
            raise DataError(where, f"truncated: the record at byte {at} has {len(head)} of its 16 header bytes")
        sec, frac, incl, _orig = struct.unpack(fmt, head)
        if incl > MAX_RECORD:
            raise DataError(where, f"corrupt record at byte {at} (claims {incl} bytes)")
        data = f.read(incl)
        if len(data) < incl:
            raise DataError(where, f"truncated: the record at byte {at} holds {len(data)} of its {incl} bytes")
        yield at, sec + frac * header.unit, data
        at += RECORD_HEADER + incl


def datagrams(f: BinaryIO, where, start: int = 0, stop: int | None = None) -> Iterator[Datagram]:
    """The UDP datagrams of a capture (``f`` open in binary mode at any position), fragments reassembled, in
    the order their last piece was captured. ``start`` / ``stop``: file offsets of the records to read (0: from
    the global header on; ``start`` must be a record's offset, e.g. a :attr:`Datagram.first`)."""
    f.seek(0)
    header = read_header(f, where)
    start = max(start, GLOBAL_HEADER)
    pending: dict[tuple, dict] = {}  # (src, dst, proto, id) -> {"parts": {offset: bytes}, "total", "first"}
    for at, t, frame in records(f, header, where, start, stop):
        ip = _ip_offset(frame, header.link)
        if ip is None or len(frame) < ip + 20:
            continue
        vihl, total_len = frame[ip], struct.unpack(">H", frame[ip + 2:ip + 4])[0]
        ihl = (vihl & 0x0F) * 4
        if vihl >> 4 != 4 or ihl < 20 or frame[ip + 9] != 17:  # IPv4 carrying UDP only
            continue
        ident, flags_frag = struct.unpack(">HH", frame[ip + 4:ip + 8])
        src, dst = frame[ip + 12:ip + 16], frame[ip + 16:ip + 20]
        body = frame[ip + ihl:ip + total_len] if total_len >= ihl else frame[ip + ihl:]
        more, offset = bool(flags_frag & 0x2000), (flags_frag & 0x1FFF) * 8
        end = at + RECORD_HEADER + len(frame)
        if more or offset:
            key = (src, dst, ident)
            entry = pending.setdefault(key, {"parts": {}, "total": None, "first": at})
            entry["parts"][offset] = body
            if not more:
                entry["total"] = offset + len(body)
            if entry["total"] is None:
                continue
            size, parts = 0, entry["parts"]
            while size in parts:  # contiguous from 0?
                size += len(parts[size])
            if size < entry["total"]:
                continue
            body = b"".join(parts[o] for o in sorted(parts))[: entry["total"]]
            first = entry["first"]
            del pending[key]
        else:
            first = at
        if len(body) < 8:
            continue
        sport, dport, ulen = struct.unpack(">HHH", body[:6])
        payload = body[8:ulen] if 8 <= ulen <= len(body) else body[8:]
        yield Datagram(src, dst, sport, dport, payload, t, first, end)
