from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT.parent / "shared" / "samples"


@pytest.fixture(scope="session")
def samples_dir() -> Path:
    if not SAMPLES.is_dir():
        pytest.skip(f"external sample recordings not found at {SAMPLES}: these are the ROS1/rosbag2 test "
                    "resources of the ros2/rosbag2 repository (rosbag2_tests/resources, rosbag2_py/test/resources, "
                    "ros2bag/test/resources), copied there with the same relative paths (see DEVELOPERS.md)")
    return SAMPLES


SMALL = dict(seconds=3.0, width=160, height=120)


@pytest.fixture(scope="session")
def synth_sessions(tmp_path_factory):
    """One small synthetic session per format, with its ground truth: {fmt: SessionTruth}."""
    from vtdata.recording import FORMATS
    from vtdata.synth import SynthConfig, synth_session

    out = tmp_path_factory.mktemp("synth")
    return {fmt: synth_session(out / f"s_{fmt}", fmt, seed=7, task="bottle_cap", cfg=SynthConfig(**SMALL)) for fmt in FORMATS}
