"""Reliability class 5: MCAP damage. One flipped byte in a chunk's opcode, length or uncompressed size, or in
the summary's Tactile schema (with and without CRCs, with the summary CRC zeroed); files truncated at 55 %,
20 %, with the footer cut off or to 100 bytes; ``vtdata synth --damage``. Every frame that the damaged file
still holds (counted independently with the ``mcap`` library where the damage loses some) is stored or
counted, the session flagged repaired or truncated, a warning names the file.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

from benchmarks._hostile import chunk_indexes, flip, rechunk, tactile_schema_byte, zero_summary_crc
from benchmarks.reliability_checks import check_ingest, stored
from benchmarks.reliability_harness import NotMeasured, Result, Verdict, cached, case, ingest, vtdata, work
from benchmarks.reliability_inputs import good
from vtdata.profiles import load_profile
from vtdata.synth import SynthConfig, synth_session


# 5. MCAP damage -----------------------------------------------------------------------------------------------------
def camera_messages(path: Path) -> int:
    """Camera messages the mcap library reads from the file's start (complete chunks of a truncated file)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topic = load_profile("glove-ros2").topic("camera")
    cams, n = set(), 0
    with open(path, "rb") as fh:
        try:
            for r in StreamReader(fh).records:
                if isinstance(r, Channel) and r.topic == topic:
                    cams.add(r.id)
                elif isinstance(r, Message) and r.channel_id in cams:
                    n += 1
        except Exception:  # noqa: BLE001 - the cut ends the read
            pass
    return n


@cached
def mcap_bases() -> dict:
    """A synthetic session rewritten with 16 KiB chunks, with and without CRCs, and a clean ingest's frames."""
    d = work("mcap")
    truth = synth_session(d / "src", "mcap", seed=11, task="bottle_cap", cfg=SynthConfig(seconds=3.0, width=96, height=72))
    out = {}
    for kind in ("crc", "nocrc"):
        path = rechunk(Path(truth.path), d / f"{kind}.mcap", 16 * 1024, crcs=kind == "crc")
        r = ingest([path], d / f"store-{kind}")
        if r.rc != 0:
            raise RuntimeError(f"the intact {kind} file does not ingest: {r.err.strip()[:300]}")
        out[kind] = (path, stored(d / f"store-{kind}")[path.name]["n_frames"])
    return out


def _mcap_case(d: Path, kind: str, damage: Callable[[Path], None], expect_rc: int = 0, all_frames: bool = False,
               independent: bool = False) -> Result:
    base, n = mcap_bases()[kind]
    bad = d / "damaged.mcap"
    shutil.copy(base, bad)
    damage(bad)
    if independent:  # what the mcap library itself reads of the damaged file
        n = min(n, camera_messages(bad))
    g = good(0)
    store = d / "store"
    res = ingest([bad, *g], store)
    runs, v = [res], Verdict()
    if expect_rc == 1:
        check_ingest(res, store, runs, v, good=g, fail=(bad.name,))
    else:
        rows = check_ingest(res, store, runs, v, good=g, kept={bad: n}, warn=(bad.name,))
        row = rows.get(bad.name)
        if row is not None:
            if all_frames and row["n_frames"] < n:
                v.problems.append(f"{row['n_frames']} of {n} frames stored where the damage loses none")
            flags = [f for f in ("repaired", "truncated") if row[f]]
            if row["n_frames"] < mcap_bases()[kind][1] and not flags:
                v.problems.append("frames were lost and the session is flagged neither repaired nor truncated")
            v.notes.append(f"flags: {', '.join(flags) or 'none'}")
    return Result(runs, v, expect_rc)


def _opcode(p: Path) -> None:
    flip(p, chunk_indexes(p)[1].chunk_start_offset)


def _length_bit(mask: int, byte: int):
    def damage(p: Path) -> None:
        flip(p, chunk_indexes(p)[1].chunk_start_offset + 1 + byte, mask)
    return damage


def _uncompressed_size(p: Path) -> None:
    flip(p, chunk_indexes(p)[1].chunk_start_offset + 9 + 16 + 4, 0x01)


def _schema_byte(where: str, zero_crc: bool = False):
    def damage(p: Path) -> None:
        at = tactile_schema_byte(p, where)[1]
        if zero_crc:
            zero_summary_crc(p)
        flip(p, at, 0x20)
    return damage


def _truncate(fraction: float | None = None, keep: int | None = None, cut_tail: int | None = None):
    def damage(p: Path) -> None:
        size = p.stat().st_size
        at = keep if keep is not None else size - cut_tail if cut_tail is not None else int(size * fraction)
        with open(p, "r+b") as fh:
            fh.truncate(at)
    return damage


case(5, "flipped chunk opcode (CRCs)")(lambda d: _mcap_case(d, "crc", _opcode, all_frames=True))
case(5, "flipped chunk opcode (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _opcode))
case(5, "flipped chunk-length bit, +256 KiB (CRCs)")(lambda d: _mcap_case(d, "crc", _length_bit(0x04, 2), all_frames=True))
case(5, "flipped chunk-length bit, +1 byte (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _length_bit(0x01, 0)))
case(5, "flipped bit in a chunk's uncompressed size (CRCs)")(lambda d: _mcap_case(d, "crc", _uncompressed_size, all_frames=True))
case(5, "flipped summary schema name byte (CRCs)")(lambda d: _mcap_case(d, "crc", _schema_byte("name"), all_frames=True))
case(5, "flipped summary schema definition byte (CRCs)")(
    lambda d: _mcap_case(d, "crc", _schema_byte("definition"), all_frames=True))
case(5, "flipped summary schema byte, summary CRC zeroed")(
    lambda d: _mcap_case(d, "crc", _schema_byte("definition", zero_crc=True), all_frames=True))
case(5, "truncated at 55%")(lambda d: _mcap_case(d, "crc", _truncate(0.55), independent=True))
case(5, "truncated at 20% (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _truncate(0.2), independent=True))
case(5, "footer cut off (last 40 bytes)")(lambda d: _mcap_case(d, "crc", _truncate(cut_tail=40), independent=True))
case(5, "truncated to 100 bytes (nothing readable)")(lambda d: _mcap_case(d, "crc", _truncate(keep=100), expect_rc=1))


def _synth_damage_case(d: Path, damage: str) -> Result:
    """``vtdata synth --damage`` as a user would write it, ingested beside a good recording."""
    # 8 s at 640x480: several 1 MiB chunks, so that the damage leaves something readable
    made = vtdata("synth", "--out", d / "src", "--seconds", "8", "--size", "640x480", "--seed", "5", "--damage", damage)
    if made.rc != 0:
        raise NotMeasured(f"vtdata synth --damage {damage} failed: {made.err.strip()[:200]}")
    bad = next((d / "src").glob("*.mcap"))
    truth = json.loads(next((d / "src").glob("*.truth.json")).read_text())
    n = min(truth["frames_written"], camera_messages(bad)) if damage == "truncate" else truth["frames_written"]
    g = good(0)
    store = d / "store"
    res = ingest([bad, *g], store)
    runs, v = [res, made], Verdict()
    if n == 0:  # nothing readable is left: the recording fails alone
        check_ingest(res, store, runs, v, good=g, fail=(bad.name,))
        return Result(runs, v, 1)
    check_ingest(res, store, runs, v, good=g, kept={bad: n}, warn=(bad.name,))
    return Result(runs, v, 0)


case(5, "vtdata synth --damage truncate")(lambda d: _synth_damage_case(d, "truncate"))
case(5, "vtdata synth --damage corrupt-chunk")(lambda d: _synth_damage_case(d, "corrupt-chunk"))
