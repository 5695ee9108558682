"""Paths that cannot be read and URLs that name no place end a command in one line naming them, with a
non-zero exit status, and cost no other recording. Permissions are real: as root (CI) the commands run
without the capability that lets root read anything (``setpriv``, util-linux)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.test_hostile_inputs import _jpeg, _recording

ROOT = Path(__file__).resolve().parents[1]
VTDATA = [sys.executable, "-m", "vtdata.cli"]
NO_OVERRIDE = ["setpriv", "--inh-caps=-dac_override,-dac_read_search", "--bounding-set=-dac_override,-dac_read_search"]


def run(*args, unprivileged: bool = True) -> subprocess.CompletedProcess:
    prefix = NO_OVERRIDE if unprivileged and os.geteuid() == 0 else []
    if prefix and shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv (util-linux): permissions cannot be denied to root")
    return subprocess.run([*prefix, *VTDATA, *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=180)


def one_line(r: subprocess.CompletedProcess) -> str:
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert "Traceback" not in r.stderr and lines, r.stderr[-2000:]
    return lines[-1]


@pytest.fixture()
def sources(tmp_path) -> dict[str, Path]:
    locked, good = tmp_path / "locked", tmp_path / "good"
    for k, folder in enumerate((locked, good)):
        folder.mkdir()
        _recording(folder / f"rec{k}", [_jpeg(seed=k * 10 + i) for i in range(5)])
    return {"locked": locked, "good": good}


def test_an_unreadable_folder_is_one_failed_recording_and_the_others_are_stored(sources, tmp_path):
    sources["locked"].chmod(0)
    try:
        r = run("ingest", sources["locked"], sources["good"], "--out", tmp_path / "store", "--image-size", "32",
                "--no-progress")
    finally:
        sources["locked"].chmod(0o755)
    assert r.returncode == 1, r.stderr[-2000:]
    assert f"{sources['locked']}: cannot be listed (Permission denied" in one_line(r)
    assert "1 ingested" in r.stdout
    r = run("probe", sources["locked"], unprivileged=False)  # readable again
    assert r.returncode == 0


def test_unreadable_parts_of_a_store_are_named(sources, tmp_path):
    store = _store(sources, tmp_path)
    shard = next((store / "shards").glob("*.tar"))
    shard.chmod(0)
    r = run("validate", store)
    assert r.returncode == 1 and f"{shard.relative_to(store)}: cannot be read (Permission denied)" in r.stderr, r
    shard.chmod(0o644)
    table = next((store / "tables" / "sessions").glob("*.parquet"))
    table.chmod(0)
    r = run("info", store)
    assert r.returncode == 2 and str(table.relative_to(store)) in one_line(r) and "ermission denied" in one_line(r)
    table.chmod(0o644)


BAD_URLS = [("s3://", "no bucket name"), ("s3:///store", "no bucket name"), ("s3://bucket/../store", "plain names"),
            ("s3://bucket//x", "plain names")]


@pytest.mark.parametrize(("url", "why"), BAD_URLS)
def test_a_url_that_names_no_place_is_refused_where_a_store_is_opened(url, why):
    import vtdata
    from vtdata.store.remote import RemoteError
    from vtdata.store.writer import Writer

    for attempt in (lambda: vtdata.open(url), lambda: Writer(url)):
        with pytest.raises(RemoteError, match=why):
            attempt()
    from vtdata.store.validate import validate_store

    (problem,) = validate_store(url)
    assert why in problem


def test_a_url_that_names_no_place_is_one_line(sources):
    url, why = BAD_URLS[0]
    for args in (("ingest", sources["good"], "--out", url, "--no-progress"), ("info", url)):
        r = run(*args, unprivileged=False)
        assert r.returncode != 0 and why in one_line(r), (args, r)


def _store(sources, tmp_path) -> Path:
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest

    store = tmp_path / "store"
    assert ingest([sources["good"]], store, IngestOptions(image_size=32), progress=False).count("ingested") == 1
    return store


def test_validate_deep_names_a_table_of_another_schema_with_resynced_checksums(sources, tmp_path):
    from vtdata.store.manifest import SCHEMA_VERSION
    from vtdata.store.validate import validate_store

    store = _store(sources, tmp_path)
    doc = json.loads((store / "manifest.json").read_text())
    name = next(t["name"] for t in doc["tables"] if t["kind"] == "frames")
    t = pq.read_table(store / name).drop_columns(["tactile_raw"])
    pq.write_table(t.append_column("extra", pa.array([1] * t.num_rows)), store / name)
    data = (store / name).read_bytes()
    for e in doc["tables"]:
        if e["name"] == name:
            e["bytes"], e["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (store / "manifest.json").write_text(json.dumps(doc, indent=1, sort_keys=True))
    for deep in (False, True):
        problems = validate_store(store, deep=deep)
        assert f"{name}: schema differs from schemas/tables/frames.json (versions 1..{SCHEMA_VERSION})" in problems
