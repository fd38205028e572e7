"""Argument helpers shared by the benchmark scripts (imported from their own folder)."""

from __future__ import annotations

import argparse
import json
import pathlib


def parse_overrides(ap: argparse.ArgumentParser, flag: str, items: list[str]) -> dict:
    """``KEY=JSON`` items of a repeatable ``flag`` as a dict; a malformed one is an
    argument error naming the flag."""
    out = {}
    for it in items:
        key, sep, val = it.partition("=")
        if not sep:
            ap.error(f"{flag} {it!r}: expected KEY=JSON")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError as err:
            ap.error(f"{flag} {it!r}: the value is not JSON ({err})")
    return out


def load_demos(paths: list[str], default: bool) -> list[tuple[str, object]]:
    """(name, demo) for every demo file given and every ``*.npz`` in the folders given,
    plus the embedded default demo when ``default``."""
    from spider_deploy.formats.demo import load_demo

    rows = []
    for p in paths:
        pa = pathlib.Path(p)
        for f in (sorted(pa.glob("*.npz")) if pa.is_dir() else [pa]):
            rows.append((f.stem, load_demo(f)))
    if default:
        from spider_deploy.demos.default import make_default_demo

        rows.append(("default", make_default_demo()))
    return rows
