"""MCAP damage that used to lose readable data (issue 17, class 5): one flipped byte in a chunk's opcode or
length, or in a summary Schema record. The intact summary's chunk index resynchronises the walk, a chunk
whose framing is damaged is kept where its CRC proves its contents (else skipped and its messages counted),
a damaged summary gives way to the CRC-checked copies inside the chunks, and every such session is flagged
``repaired`` with a warning naming the damage, in the reader's stats and in the ingest report.

The recordings are a synth session rewritten with small chunks by the real ``mcap`` writer.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode

from benchmarks._hostile import (
    chunk_indexes,
    flip,
    rechunk,
    tactile_schema_byte,
    zero_summary_crc,
)
from vtdata.cli import main as cli_main
from vtdata.profiles import detect
from vtdata.readers import open_source
from vtdata.synth import SynthConfig, damage, synth_session


def rewrite(src: Path, dst: Path, crcs: bool = True) -> Path:
    """The same messages in small zstd chunks (benchmarks/_hostile.py's rechunk)."""
    return rechunk(src, dst, crcs=crcs)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """{"crc": file, "nocrc": file}: one synth session, with and without CRCs."""
    out = tmp_path_factory.mktemp("mcapdamage")
    truth = synth_session(out / "src", "mcap", seed=11, task="bottle_cap", cfg=SynthConfig(seconds=2, width=96, height=72, world="visible"))  # the flips below were placed on these bytes
    return {kind: rewrite(Path(truth.path), out / f"{kind}.mcap", crcs=kind == "crc") for kind in ("crc", "nocrc")}


def chunks(path: Path) -> list:
    found = chunk_indexes(path)
    assert len(found) >= 5
    return found


def copy(good: Path, tmp_path: Path, name: str) -> Path:
    return Path(shutil.copy(good, tmp_path / name))


def read_all(path: Path):
    src = open_source(path)
    return src, list(src.read(detect(src.topics, source=str(path))))


# -- (a) a flipped chunk opcode -----------------------------------------------------------------------


def test_flipped_chunk_opcode_is_read_by_the_chunk_index(recordings, tmp_path):
    good = recordings["crc"]
    _, expected = read_all(good)
    second = chunks(good)[1]
    bad = copy(good, tmp_path, "opcode.mcap")
    flip(bad, second.chunk_start_offset)
    src, recs = read_all(bad)
    st = src.stats
    assert len(recs) == len(expected) and st.messages_lost == st.chunks_skipped == st.undecodable == 0
    assert st.repaired and not st.truncated
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "opcode byte is 0xf9" in w and "recovered" in w
               for w in st.warnings), st.warnings


def test_flipped_chunk_opcode_without_crc_is_skipped_and_counted(recordings, tmp_path):
    good = recordings["nocrc"]
    _, expected = read_all(good)
    second = chunks(good)[1]
    in_chunk = damage._messages_in_chunk(good, second.chunk_start_offset, second.chunk_length)
    assert in_chunk > 0
    bad = copy(good, tmp_path, "opcode.mcap")
    flip(bad, second.chunk_start_offset)
    src, recs = read_all(bad)
    st = src.stats
    assert len(recs) == len(expected) - in_chunk  # every message of every other chunk
    assert st.chunks_skipped == 1 and st.messages_lost == in_chunk and st.repaired and not st.truncated
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "opcode byte" in w and "no CRC" in w for w in st.warnings)
    assert any(f"chunk at byte {second.chunk_start_offset} held {in_chunk} messages" in w for w in st.warnings), st.warnings


# -- (b) a flipped bit in a chunk's length field ------------------------------------------------------


def test_flipped_chunk_length_bit_is_not_a_truncation(recordings, tmp_path):
    good = recordings["crc"]
    _, expected = read_all(good)
    second = chunks(good)[1]
    bad = copy(good, tmp_path, "length.mcap")
    flip(bad, second.chunk_start_offset + 1 + 2, 0x04)  # bit 2 of the length's third byte: +256 KiB
    src, recs = read_all(bad)
    st = src.stats
    assert not st.truncated and not any("without a footer" in w for w in st.warnings), st.warnings
    assert len(recs) == len(expected) and st.messages_lost == st.chunks_skipped == 0 and st.repaired
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "length field says" in w and "recovered" in w
               for w in st.warnings), st.warnings


def test_flipped_chunk_length_bit_without_crc_loses_that_chunk_only(recordings, tmp_path):
    good = recordings["nocrc"]
    _, expected = read_all(good)
    second = chunks(good)[1]
    in_chunk = damage._messages_in_chunk(good, second.chunk_start_offset, second.chunk_length)
    bad = copy(good, tmp_path, "length.mcap")
    flip(bad, second.chunk_start_offset + 1, 0x01)  # the length's lowest bit: one byte off
    src, recs = read_all(bad)
    st = src.stats
    assert not st.truncated and len(recs) == len(expected) - in_chunk
    assert st.chunks_skipped == 1 and st.messages_lost == in_chunk and st.repaired
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "length field says" in w for w in st.warnings)
    assert any(f"held {in_chunk} messages" in w for w in st.warnings), st.warnings


# the chunk record after its opcode and length (9): start and end time (8 + 8), uncompressed size (8), CRC (4),
# compression (4 + 4: "zstd"), records length (8), records
@pytest.mark.parametrize(("field", "at", "mask"), [("uncompressed size", 9 + 16 + 4, 0x01),  # +4 GiB: over the limit
                                                   ("compression", 9 + 28 + 4 + 1, 0x20),  # "zStd"
                                                   ("compression", 9 + 28, 0x02),  # its length: the fields after it shift
                                                   ("records length", 9 + 28 + 8, 0x01)])
def test_a_flipped_bit_in_a_chunk_header_field_the_index_also_holds(recordings, tmp_path, field, at, mask):
    good = recordings["crc"]
    _, expected = read_all(good)
    second = chunks(good)[1]
    bad = copy(good, tmp_path, "header.mcap")
    flip(bad, second.chunk_start_offset + at, mask)
    src, recs = read_all(bad)
    st = src.stats
    assert len(recs) == len(expected) and st.messages_lost == st.chunks_skipped == 0 and st.repaired, st
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "read by the index" in w and "recovered" in w
               and (f"its {field} field says" in w or "header is garbled" in w) for w in st.warnings), st.warnings


def test_a_damaged_record_between_chunks_is_skipped_up_to_the_next_chunk(recordings, tmp_path):
    """A message index record whose length runs into the next chunk, and one whose opcode became DATA_END:
    the walk goes on at the next indexed chunk (message index records hold no messages: nothing is lost)."""
    good = recordings["crc"]
    _, expected = read_all(good)
    first, second = chunks(good)[:2]
    mi = first.chunk_start_offset + first.chunk_length  # the first message index record after chunk 1
    data = good.read_bytes()
    assert data[mi] == Opcode.MESSAGE_INDEX
    for name, at, mask, says in (("milen.mcap", mi + 1 + 2, 0x10, "running into the chunk at byte"),
                                 ("miend.mcap", mi, Opcode.MESSAGE_INDEX ^ Opcode.DATA_END, "DATA_END record at byte")):
        bad = copy(good, tmp_path, name)
        flip(bad, at, mask)
        src, recs = read_all(bad)
        st = src.stats
        assert len(recs) == len(expected) and not st.truncated and st.repaired and st.messages_lost == 0, (name, st)
        assert any(says in w and str(second.chunk_start_offset) in w for w in st.warnings), (name, st.warnings)


def test_flipped_chunk_opcode_in_a_truncated_file(recordings, tmp_path):
    """No footer, so no chunk index: the record of unknown opcode that message index records follow is read
    as a chunk (its CRC checks); the cut is reported as before."""
    good = recordings["crc"]
    found = chunks(good)
    second = found[1]
    bad = copy(good, tmp_path, "cut.mcap")
    cut = found[3].chunk_start_offset + found[3].chunk_length // 2
    damage.truncate(bad, cut)
    before = damage._messages_in_chunk(good, found[0].chunk_start_offset, found[0].chunk_length) + sum(
        damage._messages_in_chunk(good, c.chunk_start_offset, c.chunk_length) for c in found[1:3])
    flip(bad, second.chunk_start_offset)
    src = open_source(bad)
    assert sum(src.counts.values()) == before
    recs = list(src.read(detect(src.topics)))
    st = src.stats
    assert len(recs) == before and st.truncated and st.repaired and st.messages_lost == 0
    assert any(f"chunk at byte {second.chunk_start_offset}" in w and "message index records follow it" in w for w in st.warnings)
    assert any("without a footer" in w for w in st.warnings)


# -- (c) one flipped byte in a summary Schema record -----------------------------------------------------


def same_tactile(recs: list, expected: list) -> bool:
    a, b = ([r.payload.values for r in rs if r.role == "tactile"] for rs in (recs, expected))
    return len(a) == len(b) > 0 and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("where", ["name", "definition"])
def test_damaged_summary_schema_gives_way_to_the_chunks_copy(recordings, tmp_path, where):
    good = recordings["crc"]
    ref, expected = read_all(good)
    tactile, at = tactile_schema_byte(good, where)
    bad = copy(good, tmp_path, f"schema-{where}.mcap")
    flip(bad, at, 0x20)
    src, recs = read_all(bad)
    st = src.stats
    assert src.topics == ref.topics and src.counts == ref.counts
    assert len(recs) == len(expected) and st.undecodable == st.messages_lost == st.chunks_skipped == 0  # nothing lost
    assert [(r.role, r.log_ns) for r in recs] == [(r.role, r.log_ns) for r in expected] and same_tactile(recs, expected)
    assert st.repaired and not st.truncated
    assert any("summary section fails its CRC" in w for w in st.warnings), st.warnings
    assert any(f"schema record {tactile.id}" in w and ("name" if where == "name" else "message definition") in w
               for w in st.warnings), st.warnings


def test_damaged_summary_schema_without_summary_crc_is_replaced_when_read(recordings, tmp_path):
    """A summary without a CRC cannot be told damaged at opening; the CRC-checked copy inside the chunk
    replaces it (and the decoder built from it) when the walk meets it."""
    good = recordings["crc"]
    _, expected = read_all(good)
    tactile, at = tactile_schema_byte(good, "definition")
    bad = copy(good, tmp_path, "schema-nocrc.mcap")
    zero_summary_crc(bad)
    flip(bad, at, 0x20)
    src, recs = read_all(bad)
    st = src.stats
    assert len(recs) == len(expected) and st.undecodable == st.messages_lost == 0 and st.repaired
    assert same_tactile(recs, expected)
    assert any(f"summary's copy of schema record {tactile.id}" in w and "CRC-checked copy" in w for w in st.warnings), st.warnings


# -- what the ingest report says -------------------------------------------------------------------------


def test_the_ingest_report_flags_the_session_and_names_the_damage(recordings, tmp_path, capsys):
    good = recordings["nocrc"]
    second = chunks(good)[1]
    in_chunk = damage._messages_in_chunk(good, second.chunk_start_offset, second.chunk_length)
    bad = copy(good, tmp_path, "lost.mcap")
    flip(bad, second.chunk_start_offset)
    assert cli_main(["ingest", str(bad), "--out", str(tmp_path / "store"), "--image-size", "32", "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "ingested (repaired)" in out.out and "1 repaired" in out.out, out.out
    assert f"warning: {bad}: the skipped chunk at byte {second.chunk_start_offset} held {in_chunk} messages" in out.err, out.err
