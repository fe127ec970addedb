"""Argument types shared by several commands."""

from __future__ import annotations

import argparse
import json


def guide(text: str):
    """A height, comma-separated heights along the footprint, or a JSON guide object
    (``{"per_metre": [...]}`` or ``{"outline": [[distance_m, height_m], ...]}``)."""
    text = text.strip()
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise argparse.ArgumentTypeError(f"the guide is not valid JSON: {exc}") from None
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a height, a list of heights or a JSON guide") from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one height")
    return values[0] if len(values) == 1 else values
