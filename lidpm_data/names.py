"""Sequence ids and scan names, as the readers and the store spell them (no numpy here: ``info`` uses it)."""

from __future__ import annotations

from .errors import DataError


def normalize_sequence_id(seq: str | int) -> str:
    """Two-digit sequence ids everywhere: 8 -> '08', '8' -> '08', '08' -> '08'."""
    text = str(seq).strip()
    if not text.isdigit():
        raise DataError(None, f"sequence id {seq!r} is not a number")
    return f"{int(text):02d}"


def scan_name(i: int) -> str:
    """The name of scan ``i`` in a store (records, runs): six digits, ``000123``."""
    return f"{int(i):06d}"
