"""What every benchmark script shares."""

from __future__ import annotations

import argparse
import csv
import os

from envs_mjx.base import parse_options


def int_list(parser: argparse.ArgumentParser, flag: str, text: str) -> list[int]:
    """'1,4,16' → [1, 4, 16]; anything else is a parser error naming the flag and the value."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        parser.error(f"{flag} {text!r} must be comma-separated integers")


def overrides(parser: argparse.ArgumentParser, items: list[str], flag: str = "--set",
              allowed: set[str] | None = None) -> dict:
    """['a=1', 'b=(2, 3)', 'c=text'] → {'a': 1, 'b': (2, 3), 'c': 'text'} (`parse_options`); a
    malformed item or a key outside `allowed` is a parser error."""
    try:
        out = parse_options(items)
    except ValueError as e:
        parser.error(f"{flag}: {e}")
    bad = sorted(set(out) - allowed) if allowed is not None else []
    if bad:
        parser.error(f"{flag} keys {bad} not among {', '.join(sorted(allowed))}")
    return out


def write_csv(path: str | None, rows: list[dict]) -> None:
    """Write `rows` (dicts with the same keys) to `path` as CSV; no-op without a path or rows."""
    if not path or not rows:
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
