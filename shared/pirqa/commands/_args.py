"""Argument types shared by several commands."""

from __future__ import annotations

import argparse


def guide(text: str):
    """A height, comma-separated heights along the footprint, or a JSON guide object
    (``{"per_metre": [...]}`` or ``{"outline": [[distance_m, height_m], ...]}``): the forms
    a job's ``guide_height`` accepts (:func:`pirqa.params.guide_value`)."""
    from pirqa.params import guide_value

    try:
        return guide_value(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
