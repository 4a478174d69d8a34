"""What a rerun compares before it keeps the scans an earlier run of the same output finished."""

from __future__ import annotations

import json


def config_differences(stored: dict, config: dict, ignored: set[str] | tuple[str, ...] = ()) -> list[str]:
    """The fields in which the config ``stored`` with an output and the config of a rerun differ (``a.b`` for a
    field of a nested dict), leaving out ``ignored`` top-level fields; ``config`` is compared as it would be
    stored (JSON: tuples become lists)."""
    config = json.loads(json.dumps(config))
    out = []
    for key in sorted(set(stored) | set(config)):
        if key in ignored:
            continue
        a, b = stored.get(key), config.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(f"{key}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k))
        elif a != b:
            out.append(key)
    return out


def fields_text(fields: list[str], most: int = 6) -> str:
    """``a, b, c and 4 more``: the differing fields for a one-line refusal."""
    return ", ".join(fields[:most]) + (f" and {len(fields) - most} more" if len(fields) > most else "")
