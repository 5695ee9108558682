"""What ``vtdata ingest`` (and its neighbours synth, probe, info) tell a new user: run-wide mistakes once and
before any work, no empty store left behind, and reports that agree with the store and with each other."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests import cli
from vtdata.ingest.options import IngestOptions, OptionError
from vtdata.ingest.run import ingest
from vtdata.synth import SynthConfig, synth_session

SMALL = SynthConfig(seconds=1.5, width=96, height=72)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return cli.run("vtdata", *args)


def _sessions(store: Path) -> list[dict]:
    return [r for p in sorted((store / "tables" / "sessions").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Two small glove sessions (different clock offsets)."""
    out = tmp_path_factory.mktemp("two")
    truths = [synth_session(out / f"s{k}", "mcap", seed=60 + k, task="lever", cfg=SMALL) for k in range(2)]
    return out, truths


@pytest.fixture(scope="module")
def truncated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cut")
    res = _cli("synth", "--seconds", "3", "--size", "320x240", "--out", out, "--damage", "truncate")
    assert res.returncode == 0, res.stderr
    return next(out.glob("*.mcap"))


# -- 1. mistakes about the whole run ---------------------------------------------------------------------
def test_a_missing_source_is_one_line_exit_2_and_no_store(tmp_path):
    missing, store = tmp_path / "nonexistent", tmp_path / "x"
    res = _cli("ingest", missing, "--out", store)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and str(missing) in res.stderr and "does not exist" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not store.exists()


def test_a_missing_source_with_force_leaves_the_existing_store_in_place(two, tmp_path):
    src, _ = two
    store = tmp_path / "store"
    assert ingest([src / "s0.mcap"], store, IngestOptions(image_size=32), progress=False).count("ingested") == 1
    res = _cli("ingest", tmp_path / "nope", "--out", store, "--force")
    assert res.returncode == 2 and (store / "manifest.json").exists() and not list(tmp_path.glob("store.bak-*"))


def test_an_ingest_that_stores_nothing_leaves_no_new_store_folder(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "notes.mcap").write_text("this is not a recording\n")
    store = tmp_path / "new" / "deeper" / "store"
    report = ingest([src], store, IngestOptions(image_size=32), progress=False)
    assert report.failed == 1
    assert not (tmp_path / "new").exists()  # the store and the parents this run made
    res = _cli("ingest", src, "--out", store, "--no-progress")
    assert res.returncode == 1 and "notes.mcap" in res.stderr and not (tmp_path / "new").exists()
    # a folder that was there before the run stays
    (tmp_path / "mine").mkdir()
    ingest([src], tmp_path / "mine", IngestOptions(image_size=32), progress=False)
    assert (tmp_path / "mine").is_dir()


def test_a_folder_without_recordings_is_exit_2_and_no_store(tmp_path):
    (tmp_path / "empty").mkdir()
    res = _cli("ingest", tmp_path / "empty", "--out", tmp_path / "store")
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "no recordings" in res.stderr
    assert not (tmp_path / "store").exists()


def test_a_global_option_error_is_reported_once_before_any_work(two, tmp_path):
    src, _ = two
    store = tmp_path / "store"
    res = _cli("ingest", src, "--out", store, "--threshold", "0.1,0.2", "--no-progress")
    assert res.returncode == 2
    assert res.stderr == "vtdata ingest: --threshold: expected one value or 20 (one per sensor), got 2\n"
    assert res.stdout == "" and not store.exists()  # no table, no store: nothing was read
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"a": 0.7, "b": 0.5}))
    res = _cli("ingest", src, "--out", store, "--calibration", bad, "--no-progress")
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "missing field 'c'" in res.stderr
    res = _cli("ingest", src, "--out", store, "--profile", "no-such-profile", "--no-progress")
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "unknown profile 'no-such-profile'" in res.stderr
    with pytest.raises(OptionError, match="--threshold"):
        ingest([src], store, IngestOptions(threshold=(0.1, 0.2)), progress=False)
    assert not store.exists()


# -- 2. reports that agree ---------------------------------------------------------------------------------
def test_the_clock_offset_is_in_the_ingest_report_and_in_info(two, tmp_path):
    src, truths = two
    store = tmp_path / "store"
    res = _cli("ingest", src, "--out", store, "--image-size", "32", "--no-progress")
    assert res.returncode == 0, res.stderr
    table = res.stdout.split("\n\n")[0].splitlines()
    col = table[0].split().index("clock_offset_ms")
    by_source = {line.split()[0]: line.split() for line in table[1:]}
    info = _cli("info", store, "--no-sensors")
    assert info.returncode == 0, info.stderr
    lines = info.stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("session "))
    icol = lines[head].split().index("clock_offset_ms")
    info_rows = {line.split()[0]: line.split() for line in lines[head + 1:] if line.strip()}
    for s in _sessions(store):
        truth = next(t for t in truths if Path(t.path).name == Path(s["source_path"]).name)
        shown = f"{s['clock_offset_ns'] / 1e6:.1f}"
        assert by_source[Path(s["source_path"]).name][col] == shown
        assert info_rows[s["session_id"]][icol] == shown
        assert abs(float(shown) * 1e6 - truth.clock_offset_ns) < 15e6  # the estimate, up to the latency difference
    report = ingest([src], tmp_path / "api", IngestOptions(image_size=32), progress=False)
    assert all(o.clock_offset_ms is not None for o in report.outcomes)


def test_a_truncated_file_is_truncated_not_repaired_in_summary_and_table(truncated, tmp_path):
    store = tmp_path / "store"
    res = _cli("ingest", truncated, "--out", store, "--image-size", "32", "--no-progress")
    assert res.returncode == 0, res.stderr
    (s,) = _sessions(store)
    assert s["truncated"] and not s["repaired"]
    assert "0 repaired" in res.stdout and "1 truncated" in res.stdout, res.stdout
    assert "ingested (truncated)" in res.stdout and "(repaired)" not in res.stdout


def test_recovered_messages_say_which_topics_they_count(truncated, tmp_path):
    """Ingest's camera pass reads two topics of the cut file, probe walks all of them: each says what it counted,
    and each count is that of probe's table for those topics."""
    probe = _cli("probe", truncated, "--json")
    assert probe.returncode == 0, probe.stderr
    doc = json.loads(probe.stdout)
    counts = {t["topic"]: t["count"] for t in doc["topics"]}
    (said,) = [w for w in doc["stats"]["warnings"] if "recovered" in w]
    assert f"recovered {doc['messages']} complete messages on all topics before the cut" in said
    res = _cli("ingest", truncated, "--out", tmp_path / "store", "--image-size", "32", "--no-progress")
    (said,) = [w for w in res.stderr.splitlines() if "recovered" in w]
    m = re.search(r"recovered (\d+) complete messages on the 2 topics read \(([^)]*)\) before the cut", said)
    assert m, said
    topics = m.group(2).split(", ")
    assert set(topics) == {"/camera/color/image_raw/compressed", "/camera/segmentation/compressed"}
    assert int(m.group(1)) == sum(counts[t] for t in topics) < doc["messages"]


def test_synth_and_ingest_say_whose_frames_are_missing(tmp_path):
    res = _cli("synth", "--seconds", "2", "--size", "96x72", "--seed", "3", "--out", tmp_path / "src")
    assert res.returncode == 0, res.stderr
    truth = json.loads(next((tmp_path / "src").glob("*.truth.json")).read_text())
    head = res.stdout.splitlines()[0].split()
    assert "not_recorded" in head and "dropped" not in head
    assert f"{truth['frames_dropped']} frames not recorded (simulated camera drops" in res.stdout
    ing = _cli("ingest", tmp_path / "src", "--out", tmp_path / "store", "--image-size", "32", "--no-progress")
    assert ing.returncode == 0, ing.stderr
    assert "0 frames read but not stored (dropped_frames)" in ing.stdout


def test_force_announces_each_backup_and_keeps_only_the_newest_two(two, tmp_path):
    src, _ = two
    store = tmp_path / "store"
    assert _cli("ingest", src / "s0.mcap", "--out", store, "--image-size", "32", "--no-progress").returncode == 0
    said = []
    for _ in range(3):
        res = _cli("ingest", src / "s0.mcap", "--out", store, "--image-size", "32", "--no-progress", "--force")
        assert res.returncode == 0, res.stderr
        said.append(res.stderr)
    assert f"kept at {store}.bak-0" in said[0] and f"kept at {store}.bak-2" in said[2]
    assert f"removed the older backup {store}.bak-0" in said[2] and "removed" not in said[0] + said[1]
    assert sorted(p.name for p in tmp_path.glob("store.bak-*")) == ["store.bak-1", "store.bak-2"]
    assert (store / "manifest.json").is_file()
