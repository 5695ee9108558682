"""vtdata ingest --ray on a real local Ray cluster (started by the run, 2 CPUs)."""

from __future__ import annotations

import shutil

from tests.test_remote import INGEST, cli, local_files, objects


def test_ray_ingest_is_byte_identical_and_reruns_continue(tmp_path, s3):
    rec = tmp_path / "rec"
    cli("synth", "--sessions", 4, "--seconds", 1.5, "--size", "80x60", "--seed", 11, "--out", rec)
    bad = rec / "zz_broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)  # a recording that cannot be read: a failed task, not a failed run
    # the first two recordings only, then all: the rerun skips what is stored
    first = tmp_path / "first"
    first.mkdir()
    for p in sorted(rec.glob("session_00[01].mcap")):
        shutil.copy(p, first / p.name)
    url = s3.bucket("ray-store") + "/store"
    # the first task's worker dies (as on a lost node): Ray runs it again, nothing is lost
    ray = cli("ingest", first, "--out", url, *INGEST, "--ray", "--workers", 2,
              env={"VTDATA_FAULT": f"task-dies-once:{tmp_path / 'died'}"})
    assert (tmp_path / "died").exists() and "2 ingested" in ray.stdout
    ray = cli("ingest", rec, "--out", url, *INGEST, "--ray", "--workers", 2, check=False)
    assert ray.returncode == 1, ray.stderr  # the broken one
    assert "2 ingested, 0 already present" not in ray.stdout and "2 already present" in ray.stdout
    assert "zz_broken.mcap" in ray.stdout + ray.stderr
    # one machine, same order of runs: a store of the first two, then all
    two = tmp_path / "two"
    cli("ingest", first, "--out", two, *INGEST)
    cli("ingest", rec, "--out", two, *INGEST, check=False)
    assert objects(url) == local_files(two)
