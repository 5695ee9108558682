"""Segmentation labels: one statement in schemas/segmentation.json, read by every package that uses them."""

from __future__ import annotations

import json

from vtdata.contract import schemas_dir
from vtdata.labels import LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT, segmentation_labels


def test_contract_states_each_label_once_with_a_doc_line():
    doc = json.loads((schemas_dir() / "segmentation.json").read_text(encoding="utf-8"))
    assert doc["schema_version"] == 1
    values = [e["value"] for e in doc["labels"]]
    names = [e["name"] for e in doc["labels"]]
    assert len(set(values)) == len(values) and len(set(names)) == len(names)
    assert all(0 <= v < 255 for v in values)  # uint8 masks; 255 marks "no mask" in vtmae.analysis.read_masks
    assert all(e["doc"].strip() for e in doc["labels"])
    assert segmentation_labels() == {"background": 0, "hand": 1, "object": 2}
    assert (LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT) == (0, 1, 2)


def test_synth_analysis_and_envs_use_the_contract():
    from vtdata.synth import scene
    from vtmae import analysis
    from vtpolicy.envs import SEG_BACKGROUND, SEG_HAND, SEG_OBJECT

    contract = (LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT)
    assert contract == (scene.LABEL_BACKGROUND, scene.LABEL_HAND, scene.LABEL_OBJECT)
    assert contract == (analysis.LABEL_BACKGROUND, analysis.LABEL_HAND, analysis.LABEL_OBJECT)
    assert contract == (SEG_BACKGROUND, SEG_HAND, SEG_OBJECT)
    assert analysis.HAND_OBJECT == (LABEL_HAND, LABEL_OBJECT)
