"""Hostile bytes, one home for the tests and the reliability benchmark: small recordings made with the real
writers, image headers that lie about their size, a billion-laughs ``metadata.yaml``, MCAP files rechunked and
damaged byte by byte, and stores tampered with their checksums re-synced.

The tests import these as ``benchmarks._hostile``; the benchmarks under ``benchmarks/`` import them the same
way (never anything of ``tests/``).
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Footer
from mcap.writer import CompressionType, Writer

from vtdata.recording import open_recording
from vtdata.store.manifest import MANIFEST

T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


# -- images ---------------------------------------------------------------------------------------------------
def jpeg_noise(seed: int = 0, h: int = 48, w: int = 64, blur: int = 0, quality: int = 90) -> bytes:
    """An ``h`` x ``w`` JPEG of uniform noise (``blur``: a Gaussian sigma first, fewer bytes to decode)."""
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), np.uint8)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def claiming(data: bytes, h: int, w: int) -> bytes:
    """``data`` with its JPEG SOF or PNG IHDR rewritten to declare ``h`` x ``w`` (the rest unchanged)."""
    out = bytearray(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        out[16:24] = struct.pack(">II", w, h)
        return bytes(out)
    i = data.index(b"\xff\xc0")
    out[i + 5 : i + 9] = struct.pack(">HH", h, w)
    return bytes(out)


LAUGHS = """rosbag2_bagfile_information:
  version: 5
  a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
  b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
  c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
  d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
  e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
  f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
  g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
  relative_file_paths: [*g,*g,*g,*g,*g,*g,*g,*g,*g]
"""
"""A ``metadata.yaml`` whose aliases expand to 9^8 strings (a billion laughs)."""


# -- recordings ------------------------------------------------------------------------------------------------
def raw_mask(rec, stamp_ns: int, png: bytes) -> None:
    """A segmentation CompressedImage holding ``png`` as it is (a hostile header, a truncated file)."""
    msg = rec._types["sensor_msgs/msg/CompressedImage"](header=rec._header(stamp_ns, "camera"), format="png",
                                                        data=np.frombuffer(png, np.uint8))
    rec._emit("segmentation", "sensor_msgs/msg/CompressedImage", msg, stamp_ns)


def frames_recording(path: Path, frames: list[bytes], masks: list[bytes] | None = None) -> Path:
    """A small MCAP recording: the given camera payloads at 30 Hz (and raw mask payloads), tactile at 200 Hz
    around them."""
    with open_recording(path, "mcap") as rec:
        for k in range(-2, len(frames) * 7 + 2):
            rec.tactile(T0 + k * 5_000_000, np.full(20, 0.3, np.float32))
        for i, data in enumerate(frames):
            rec.image(T0 + i * FRAME_NS, data)
            if masks is not None:
                raw_mask(rec, T0 + i * FRAME_NS, masks[i])
    return Path(rec.path)


def glove(rec, frames: int, joints: bool = False, after_frame=None) -> None:
    """Tactile at 200 Hz, optionally joints at 100 Hz, camera frames at 30 Hz; ``after_frame(rec, i, stamp)``
    writes what follows each frame (its mask)."""
    for k in range(-2, frames * 7 + 2):
        rec.tactile(T0 + k * 5_000_000, np.full(20, 0.3, np.float32))
    if joints:
        for k in range(frames * 3):
            rec.joints(T0 + k * 10_000_000, [f"j{i}" for i in range(24)], np.zeros(24))
    for i in range(frames):
        rec.image(T0 + i * FRAME_NS, jpeg_noise(seed=i, quality=95))
        if after_frame is not None:
            after_frame(rec, i, T0 + i * FRAME_NS)


# -- MCAP damage -------------------------------------------------------------------------------------------------
MCAP_HEAD = struct.Struct("<BQ")
"""An MCAP record's opcode and length."""
MCAP_FOOTER = 1 + 8 + 8 + 8 + 4
"""The footer record's bytes (before the closing magic)."""


def rechunk(src: Path, dst: Path, chunk_size: int = 16 * 1024, crcs: bool = True) -> Path:
    """The same messages with small zstd chunks (the real ``mcap`` writer), so that damage hits one chunk of
    many; ``crcs`` False: no chunk or summary CRCs."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=crcs)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    return dst


def chunk_indexes(path: Path) -> list:
    """The summary's chunk indexes in file order."""
    with open(path, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def flip(path: Path, at: int, mask: int = 0xFF) -> None:
    """XOR the byte at ``at`` with ``mask``."""
    data = bytearray(path.read_bytes())
    data[at] ^= mask
    path.write_bytes(bytes(data))


def summary_records(path: Path) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the summary section's records."""
    data = path.read_bytes()
    at = len(data) - 8 - MCAP_FOOTER
    assert MCAP_HEAD.unpack_from(data, at) == (Opcode.FOOTER, MCAP_FOOTER - MCAP_HEAD.size)
    foot = Footer.read(ReadDataStream(io.BytesIO(data[at + MCAP_HEAD.size : at + MCAP_FOOTER])))
    out, pos = [], foot.summary_start
    while pos < at:
        opcode, length = MCAP_HEAD.unpack_from(data, pos)
        out.append((pos, opcode, length))
        pos += MCAP_HEAD.size + length
    return out


def zero_summary_crc(path: Path) -> None:
    """Set the footer's summary CRC to 0 (not checked)."""
    data = bytearray(path.read_bytes())
    at = len(data) - 8 - 4
    data[at : at + 4] = b"\0\0\0\0"
    path.write_bytes(bytes(data))


def tactile_schema_byte(path: Path, where: str):
    """(the Tactile schema, the offset of a byte of its name or message definition in the summary's copy)."""
    with open(path, "rb") as fh:
        tactile = next(s for s in make_reader(fh).get_summary().schemas.values() if s.name == "vtdex_msgs/msg/Tactile")
    at, length = [(at, length) for at, opcode, length in summary_records(path) if opcode == Opcode.SCHEMA][tactile.id - 1]
    # the body: id(2) name(4 + n) encoding(4 + n) data(4 + n)
    name_at = MCAP_HEAD.size + 2 + 4
    data_at = name_at + len(tactile.name) + 4 + len(tactile.encoding) + 4
    offset = name_at + 5 if where == "name" else data_at + len(tactile.data) // 3
    assert offset < MCAP_HEAD.size + length
    return tactile, at + offset


def lying_summary(path: Path) -> str:
    """Rename the joints channel in the MCAP summary's copy only (same length; summary CRC set to 0, i.e.
    not checked): the chunks' CRC-checked copy keeps the real name. Returns the summary's name."""
    data = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        topic = next(c.topic for c in make_reader(fh).get_summary().channels.values() if "joint" in c.topic)
    at = len(data) - 8 - 29  # the footer record before the closing magic
    op, _, summary_start, _, _ = struct.unpack("<BQQQI", bytes(data[at:at + 29]))
    assert op == 0x02
    i = data.find(topic.encode(), summary_start)
    lie = topic[:-1] + "z"
    data[i:i + len(topic)] = lie.encode()
    struct.pack_into("<I", data, at + 25, 0)
    path.write_bytes(bytes(data))
    return lie


# -- stores ---------------------------------------------------------------------------------------------------------
def resync(root: Path, name: str) -> None:
    """Write the manifest's size and sha256 of ``name`` again (as a careless repair would)."""
    doc = json.loads((root / MANIFEST).read_text())
    data = (root / name).read_bytes()
    for entry in doc["tables"] + doc["shards"]:
        if entry["name"] == name:
            entry["bytes"], entry["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (root / MANIFEST).write_text(json.dumps(doc, indent=1, sort_keys=True))


def rename_session(root: Path, new: str) -> str:
    """Replace the first session's id in the sessions and frames tables, the manifest's checksums re-synced
    (its own list of sessions keeps to its schema). Returns the old id."""
    doc = json.loads((root / MANIFEST).read_text())
    old = sorted(doc["sessions"])[0]
    for entry in doc["tables"]:
        if entry["kind"] in ("sessions", "frames"):
            t = pq.read_table(root / entry["name"])
            ids = [new if s == old else s for s in t["session_id"].to_pylist()]
            t = t.set_column(t.schema.get_field_index("session_id"), t.schema.field("session_id"), pa.array(ids))
            pq.write_table(t, root / entry["name"])
    for entry in doc["tables"]:
        resync(root, entry["name"])
    return old


def table_part(root: Path, kind: str) -> str:
    """The manifest's (first) part of table ``kind``."""
    return next(t["name"] for t in json.loads((root / MANIFEST).read_text())["tables"] if t["kind"] == kind)


def rewrite_parquet(root: Path, name: str, edit) -> None:
    """Part ``name`` rewritten with its row groups ``edit(groups, schema)`` (one row group per session, as
    written)."""
    pf = pq.ParquetFile(root / name)
    groups = edit([pf.read_row_group(g) for g in range(pf.num_row_groups)], pf.schema_arrow)
    with pq.ParquetWriter(root / name, pf.schema_arrow, compression="zstd") as w:
        for g in groups:
            w.write_table(g)


def change_column_value(root: Path) -> str:
    """One frame's ``tactile_raw`` changed in the frames table (not a key column), re-synced; the part."""
    name = table_part(root, "frames")

    def edit(groups, schema):
        raw = groups[0]["tactile_raw"].to_pylist()
        raw[3] = [x + 1.0 for x in raw[3]]
        i = schema.get_field_index("tactile_raw")
        groups[0] = groups[0].set_column(i, schema.field(i), pa.array(raw, schema.field(i).type))
        return groups

    rewrite_parquet(root, name, edit)
    resync(root, name)
    return name


def zero_column_pages(root: Path) -> str:
    """16 bytes zeroed inside ``tactile_raw``'s data page of the frames table (not a key column), re-synced;
    the part."""
    name = table_part(root, "frames")
    meta = pq.ParquetFile(root / name).metadata
    col = meta.row_group(0).column(meta.schema.to_arrow_schema().get_field_index("tactile_raw"))
    data = bytearray((root / name).read_bytes())
    start = col.data_page_offset + col.total_compressed_size // 2
    data[start : start + 16] = bytes(16)
    (root / name).write_bytes(bytes(data))
    resync(root, name)
    return name


def damage_jpeg_body(root: Path) -> dict:
    """24 random bytes in the body of a JPEG of the first shard (its header intact), re-synced; that frame's
    row (``shard``, ``key``, ...)."""
    name = json.loads((root / MANIFEST).read_text())["shards"][0]["name"]
    rows = [r for r in pq.read_table(root / "tables" / "frames").to_pylist() if r["shard"] == name]
    r = rows[len(rows) // 2]
    data = bytearray((root / name).read_bytes())
    mid = r["image_offset"] + r["image_bytes"] * 2 // 3
    data[mid : mid + 24] = np.random.default_rng(0).integers(0, 256, 24, np.uint8).tobytes()
    (root / name).write_bytes(bytes(data))
    resync(root, name)
    return r


def swap_split(root: Path) -> str:
    """The first shard's split swapped in the manifest; the shard."""
    doc = json.loads((root / MANIFEST).read_text())
    shard = doc["shards"][0]
    shard["split"] = "val" if shard["split"] == "train" else "train"
    (root / MANIFEST).write_text(json.dumps(doc, indent=1, sort_keys=True))
    return shard["name"]
