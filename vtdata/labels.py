"""Segmentation labels (``schemas/segmentation.json``): what each pixel value of a frame mask means.

The synthetic scenes draw them, the simulated tasks render them and the attention analysis reads them;
all three take the values from here.
"""

from __future__ import annotations

from vtdata.contract import load_json


def segmentation_labels() -> dict[str, int]:
    """Label name -> pixel value, in the contract's order (background, hand, object)."""
    return {entry["name"]: int(entry["value"]) for entry in load_json("segmentation.json")["labels"]}


_LABELS = segmentation_labels()
LABEL_BACKGROUND: int = _LABELS["background"]
LABEL_HAND: int = _LABELS["hand"]
LABEL_OBJECT: int = _LABELS["object"]
