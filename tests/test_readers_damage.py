"""vtdata.readers on damaged recordings: recovered and counted, repaired, or refused in one plain line.

The recordings are those of ``test_readers.py`` (:func:`~tests.test_readers.synth_sessions`).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from benchmarks._hostile import rechunk
from tests.test_readers import synth_sessions
from vtdata.cli import main as cli_main
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.profiles import ProfileMismatch, detect
from vtdata.readers import CameraInfo, Image, Joints, SourceError, Tactile, open_source
from vtdata.readers.source import MAX_RECORD_BYTES
from vtdata.store.validate import validate_store
from vtdata.synth import SynthConfig, damage, synth_session


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    return synth_sessions(tmp_path_factory.mktemp("damage"))


def chunk_counts(path: Path) -> list[tuple[int, int]]:
    """(chunk end offset, messages in it) of an intact file."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return [(c.chunk_start_offset + c.chunk_length, damage._messages_in_chunk(path, c.chunk_start_offset, c.chunk_length))
            for c in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)]


def test_truncated_mcap_recovers_complete_records(sessions, tmp_path):
    path = rechunk(sessions["mcap"][1], tmp_path / "t.mcap")
    chunks = chunk_counts(path)
    assert len(chunks) >= 5
    cut = damage.truncate(path)
    with open(path, "rb") as fh, pytest.raises(Exception):  # noqa: B017 (what the stock reader does)
        list(make_reader(fh).iter_messages())
    src = open_source(path)
    assert src.stats.truncated and any("truncated" in w for w in src.stats.warnings)
    before_cut = sum(n for end, n in chunks if end <= cut)
    assert sum(src.counts.values()) == before_cut > 0
    recs = list(src.read(detect(src.topics)))
    assert len(recs) == before_cut and src.stats.undecodable == 0 and src.stats.truncated
    assert all(isinstance(r.payload, Tactile | Image | Joints | CameraInfo | str) for r in recs)


def test_corrupt_chunk_is_skipped_and_counted(sessions, tmp_path):
    good = rechunk(sessions["mcap"][1], tmp_path / "good.mcap")
    bad = shutil.copy(good, tmp_path / "bad.mcap")
    _, lost_in_chunk = damage.corrupt_chunk(Path(bad))
    total = sum(open_source(good).counts.values())
    src = open_source(bad)
    assert sum(src.counts.values()) == total  # the summary's counts; the damage shows when reading
    recs = list(src.read(detect(src.topics)))
    assert src.stats.chunks_skipped == 1 and src.stats.messages_lost == lost_in_chunk > 0
    assert len(recs) + src.stats.messages_lost == total
    assert src.stats.undecodable == 0 and any("damaged" in w for w in src.stats.warnings)
    assert src.stats.repaired and not src.stats.truncated  # a lost chunk flags the session (issue 17, class 5)
    assert any(f"held {lost_in_chunk} messages" in w and "lost" in w for w in src.stats.warnings), src.stats.warnings
    recs2 = list(src.read(detect(src.topics)))  # a second read does not double the counts
    assert len(recs2) == len(recs) and src.stats.chunks_skipped == 1


def test_message_level_damage_passes_through(tmp_path):
    truth = synth_session(tmp_path / "w", "mcap", seed=2, cfg=SynthConfig(seconds=1, width=96, height=72, damage="wrong-length",
                                                                           damage_fraction=0.2))
    src = open_source(truth.path)
    lengths = {len(r.payload.values) for r in src.read({"tactile": "/glove/tactile"})}
    assert 20 in lengths and lengths & {19, 21}  # lengths are validated later, not here


def test_bad_files_raise_source_error(sessions, tmp_path):
    cases = {}
    (cases.setdefault("empty", tmp_path / "empty.mcap")).write_bytes(b"")
    (cases.setdefault("text", tmp_path / "text.mcap")).write_text("hello, I am not a recording\n")
    cut = cases.setdefault("ten", tmp_path / "ten.mcap")
    cut.write_bytes(sessions["mcap"][1].read_bytes()[:10])
    (cases.setdefault("dir", tmp_path / "dir.mcap")).mkdir()
    bag = cases.setdefault("ros1-truncated", tmp_path / "cut.bag")
    bag.write_bytes(sessions["ros1"][1].read_bytes()[:20000])
    for name, path in cases.items():
        with pytest.raises(SourceError) as err:
            open_source(path)
        assert str(path) in str(err.value), name
    locked = Path(shutil.copy(sessions["mcap"][1], tmp_path / "locked.mcap"))
    locked.chmod(0)
    try:
        if os.geteuid() == 0:  # root reads anyway: the recording opens
            assert open_source(locked).counts == open_source(sessions["mcap"][1]).counts
        else:
            with pytest.raises(SourceError, match="cannot be read"):
                open_source(locked)
    finally:
        locked.chmod(0o644)


def test_oversized_record_is_refused(tmp_path):
    path = tmp_path / "huge.mcap"
    with open(path, "wb") as fh:  # a sparse file whose only record claims 600 MB
        fh.write(b"\x89MCAP0\r\n" + bytes([0x05]) + (600 * 2**20).to_bytes(8, "little"))
        fh.truncate(8 + 9 + 600 * 2**20 + 100)
    with pytest.raises(SourceError, match=f"limit of {MAX_RECORD_BYTES}"):
        open_source(path)


# -- rosbag2 repairs (synth bags edited) --------------------------------------------------------------


def test_metadata_disagreeing_with_storage_is_repaired(sessions, tmp_path):
    for fmt in ("ros2-sqlite3", "ros2-mcap"):
        bag = shutil.copytree(sessions[fmt][1], tmp_path / fmt)
        meta = bag / "metadata.yaml"
        text = meta.read_text()
        assert "message_count: 400" in text
        meta.write_text(text.replace("message_count: 400", "message_count: 5").replace("reliability: 1", "reliability: 2"))
        src = open_source(bag)
        assert src.stats.repaired and src.counts["/glove/tactile"] == 400
        assert any("disagrees" in w and "/glove/tactile" in w for w in src.stats.warnings)
        assert len(list(src.read({"tactile": "/glove/tactile"}))) == 400
        meta.unlink()
        src = open_source(bag)  # not a repair: rosbag2 keeps the metadata in the storage too, and it is read there
        assert not src.stats.repaired and any("no metadata.yaml" in w and "read from the" in w for w in src.stats.warnings)
        if fmt == "ros2-sqlite3":
            assert any("read from the database itself" in w for w in src.stats.warnings)
        assert len(list(src.read({"tactile": "/glove/tactile"}))) == 400


def test_zstd_file_compressed_bag(sessions, tmp_path):
    import zstandard

    bag = shutil.copytree(sessions["ros2-sqlite3"][1], tmp_path / "zbag")
    db = next(bag.glob("*.db3"))
    (bag / (db.name + ".zstd")).write_bytes(zstandard.ZstdCompressor().compress(db.read_bytes()))
    db.unlink()
    meta = bag / "metadata.yaml"
    text = meta.read_text().replace(f"- {db.name}", f"- {db.name}.zstd").replace(f"path: {db.name}", f"path: {db.name}.zstd")
    meta.write_text(text.replace('compression_format: ""', "compression_format: zstd").replace('compression_mode: ""', "compression_mode: FILE"))
    src = open_source(bag)
    assert not src.stats.repaired, src.stats.warnings
    assert len(list(src.read({"tactile": "/glove/tactile"}))) == 400
    src.close()




# -- what the user sees -------------------------------------------------------------------------------


def test_source_error_messages_are_plain(sessions, tmp_path, capsys):
    """A SourceError says what was found and expected, in one line that starts with the file, and
    ``vtdata probe`` and ``vtdata ingest`` print it as that one line, without a traceback."""
    mcap, bag = sessions["mcap"][1].read_bytes(), sessions["ros1"][1].read_bytes()
    cases = {  # name: (bytes, what the message must say)
        "v12.bag": (b"#ROSBAG V1.2\n" + b"\0" * 64, "ROS1 bag format '1.2' is not supported, expected bag format 2.0"),
        "empty.mcap": (b"", "is empty (0 bytes), expected a recording"),
        "text.mcap": (b"hello, I am not a recording\n", "not a recording (starts with b'hello, I am not '); expected MCAP"),
        "four.mcap": (mcap[:4], "truncated to 4 bytes, only part of the MCAP magic"),
        "cut.bag": (bag[:20000], "cannot be read as a ROS1 bag v2.0"),
    }
    messages = []
    for name, (data, says) in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(SourceError) as err:
            open_source(path)
        text = str(err.value)
        assert text.startswith(f"{path}: ") and says in text and "\n" not in text, text
        messages.append(text)
    paths = [str(tmp_path / name) for name in cases]
    assert cli_main(["probe", *paths]) == 1
    out = capsys.readouterr()
    assert out.out == "" and out.err.splitlines() == [f"vtdata probe: {m}" for m in messages]
    assert cli_main(["ingest", *paths, "--out", str(tmp_path / "store"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    by_path = dict(zip(paths, messages, strict=True))
    assert err.splitlines() == [f"error: {by_path[p]}" for p in sorted(paths)]  # found in path order


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2-sqlite3"])
def test_random_damage_is_counted_or_refused_and_every_file_reported(sessions, tmp_path, fmt):
    """Flipped bytes and cuts anywhere. Read directly, each damaged file either raises a SourceError (or,
    its topics damaged, a ProfileMismatch) in one line naming the file, or reads to its end with every
    message of the recording delivered or counted as lost or undecodable, and warned about naming the
    file. Ingested together, every damaged file has its outcome: refused with the same message, or
    ingested with the messages it lost counted as dropped. (Not asserted: that the outcome repeats the
    reader's warnings. Ingest passes on those of its second pass only, so damage that only its first
    pass meets is counted but not warned about.)"""
    src_path = sessions[fmt][1]
    original = open_source(src_path)
    total = sum(1 for _ in original.read(detect(original.topics)))
    data_file = src_path if src_path.is_file() else next(src_path.glob("*.db3"))
    blob = data_file.read_bytes()
    rng = np.random.default_rng(0)
    refused, lossy, damaged = {}, set(), []
    for k in range(25):
        work = tmp_path / f"{k}"
        target = work / (src_path.name if src_path.is_file() else data_file.name)
        if src_path.is_dir():
            shutil.copytree(src_path, work)
        else:
            work.mkdir()
        mutated = bytearray(blob)
        if k % 3 == 0:
            mutated = mutated[: int(rng.integers(1, len(blob)))]
        else:
            for at in rng.integers(0, len(blob), size=int(rng.integers(1, 40))):
                mutated[at] ^= 0xFF
        target.write_bytes(bytes(mutated))
        path = (work if src_path.is_dir() else target).resolve()
        damaged.append(path)
        try:
            src = open_source(path)
            n = sum(1 for _ in src.read(detect(src.topics, source=str(path))))
        except (SourceError, ProfileMismatch) as exc:
            assert "\n" not in str(exc) and str(exc).startswith(str(path)), str(exc)
            refused[path] = str(exc)
            continue
        st = src.stats
        assert n <= total and n + st.messages_lost + st.undecodable >= total, (k, n, st)  # nothing vanishes unsaid
        if n < total:
            lossy.add(path)
            assert st.warnings and all(str(path) in w for w in st.warnings), st.warnings
    assert refused and lossy  # both kinds of outcome were met
    report = ingest(damaged, tmp_path / "store", IngestOptions(image_size=32), progress=False)
    outcomes = {Path(o.source): o for o in report.outcomes}
    assert len(report.outcomes) == len(outcomes) and sorted(outcomes) == sorted(damaged)
    for path, o in outcomes.items():
        assert o.status in ("ingested", "failed"), o
        if path in refused:
            assert o.status == "failed" and o.message == refused[path]
        if o.status == "failed":
            assert "\n" not in o.message and o.message.startswith(str(path)), o.message
        elif path in lossy:
            assert o.dropped_messages > 0, o
    assert not report.count("ingested") or validate_store(tmp_path / "store") == []
