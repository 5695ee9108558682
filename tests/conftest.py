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


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A moto S3 server for the session, its endpoint and test credentials in the environment (for this
    process and the CLI subprocesses it starts), and a private VTDATA_CACHE."""
    from benchmarks._s3server import S3_ENV, S3Server

    server = S3Server()
    saved = {k: os.environ.get(k) for k in (*S3_ENV, "VTDATA_CACHE")}
    os.environ.update(server.env(), VTDATA_CACHE=str(tmp_path_factory.mktemp("vtdata-cache")))
    try:
        yield server
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3, request):
    """A new bucket on the session's S3 server; its ``s3://`` URL."""
    import re

    name = re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:40].strip("-") + f"-{os.getpid() % 1000}"
    return s3.bucket(name)
