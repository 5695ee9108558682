"""Hostile inputs (issue 17): sizes a header or a file declares are bounded before anything is decoded,
parsed or unpickled; and ``vtdata validate --deep`` finds the damage that re-synced checksums hide.

Recordings, trees and stores are made here with the real writers (small: a dozen frames).
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import vtdata
from benchmarks._hostile import (
    LAUGHS,
    change_column_value,
    claiming,
    damage_jpeg_body,
    jpeg_noise,
    swap_split,
    zero_column_pages,
)
from benchmarks._hostile import frames_recording as _recording
from benchmarks._hostile import resync as _resync
from vtdata import images
from vtdata.cli import main as cli_main
from vtdata.importers import vtdexmanip
from vtdata.ingest.images import ImagePool, ImageSpec, LocalImages, encode_frame
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.readers import open_source, records
from vtdata.readers.records import Image
from vtdata.recording import open_recording
from vtdata.store.manifest import ManifestError
from vtdata.store.validate import validate_store

SPEC = ImageSpec(size=32, crop="center", jpeg_quality=90)


# -- hostile image headers ---------------------------------------------------------------------------------
def _jpeg(h: int = 48, w: int = 64, seed: int = 0) -> bytes:
    return jpeg_noise(seed, h, w, quality=95)


def _png(h: int = 48, w: int = 64) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w), np.uint8))[1].tobytes()


@pytest.mark.parametrize("h, w", [(20000, 20000), (65500, 65500), (48, 9000)])
@pytest.mark.parametrize("kind", ["jpeg", "png"])
def test_a_header_declaring_a_huge_frame_is_refused_before_any_decoding(kind, h, w, monkeypatch):
    data = claiming(_jpeg() if kind == "jpeg" else _png(), h, w)

    def no_decoding(*args, **kwargs):
        raise AssertionError("a frame over the bounds was handed to a decoder")

    monkeypatch.setattr(images.cv2, "imdecode", no_decoding)
    monkeypatch.setattr(images.simplejpeg, "decode_jpeg_header", no_decoding)
    assert encode_frame(SPEC, Image(kind, data), None) == (None, None)
    assert images.decode_image(Image(kind, data)) is None
    assert images.declared_size(data) == (kind.upper(), h, w)
    why = images.refusal(Image(kind, data))
    assert f"{w}x{h}" in why and "8192" in why and "40 megapixels" in why


def test_junk_before_the_frame_header_does_not_hide_its_size(monkeypatch):
    """libjpeg skips bytes between marker segments (with a warning) and decodes what the SOF declares."""
    data = claiming(_jpeg(), 20000, 20000)
    i = data.index(b"\xff\xc0")
    data = data[:i] + b"junk\x00\xff\x00" + data[i:]
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a: pytest.fail("handed to a decoder"))
    assert encode_frame(SPEC, Image("jpeg", data), None) == (None, None)
    assert images.declared_size(data) == ("JPEG", 20000, 20000)


def test_frames_within_the_bounds_decode_as_before():
    jpg, png = encode_frame(SPEC, Image("jpeg", _jpeg()), Image("png", _png()))
    assert jpg is not None and png is not None
    # the mask alone over the bounds: the frame is kept, without a mask
    jpg, png = encode_frame(SPEC, Image("jpeg", _jpeg()), Image("png", claiming(_png(), 30000, 30000)))
    assert jpg is not None and png is None
    # a broken header is left to the decoder, which refuses it as before
    assert encode_frame(SPEC, Image("jpeg", b"\xff\xd8 not a jpeg"), None) == (None, None)
    assert images.declared_size(_jpeg(48, 64)) == ("JPEG", 48, 64)


def test_the_bound_is_an_ingest_option(tmp_path):
    assert IngestOptions().max_image_mp * 1e6 == images.MAX_IMAGE_PIXELS  # one default, stated twice, held equal
    small = ImageSpec.of(IngestOptions(image_size=32, max_image_mp=0.002))  # 2000 pixels
    assert encode_frame(small, Image("jpeg", _jpeg(48, 64)), None) == (None, None)
    assert encode_frame(ImageSpec.of(IngestOptions(image_size=32)), Image("jpeg", _jpeg(48, 64)), None)[0] is not None
    big = ImageSpec.of(IngestOptions(max_image_mp=400))
    assert (big.max_side, big.max_pixels) == (20000, 400_000_000)  # the side bound never refuses a square within it
    from vtdata.cli import build_parser
    from vtdata.ingest.flags import options_from_args

    args = build_parser().parse_args(["ingest", "rec", "--out", "store", "--max-image-mp", "2.5"])
    assert options_from_args(IngestOptions, args, "vtdata ingest").max_image_mp == 2.5


def test_a_store_reader_refuses_to_decode_a_huge_jpeg_header():
    from vtdata.images import decode_rgb

    with pytest.raises(ValueError) as info:
        decode_rgb(claiming(_jpeg(), 20000, 20000), where="session s frame 3")
    assert str(info.value).startswith("session s frame 3: the JPEG header declares 20000x20000 px")
    assert decode_rgb(_jpeg()).shape == (48, 64, 3)


@pytest.mark.parametrize("where", ["local", "pool"])
def test_a_refused_frame_is_named_where_it_was_read(where):
    notes: list[str] = []  # what the source's stats.warn would hold
    origin = records.Origin(Path("rec.mcap"), "/camera/image/compressed", 7, 1234, notes.append)
    hostile = Image("jpeg", claiming(_jpeg(), 20000, 20000), origin=origin)
    items = [(0, Image("jpeg", _jpeg()), None), (1, hostile, None), (2, Image("jpeg", _jpeg()), None)]
    pool = LocalImages() if where == "local" else ImagePool(2)
    try:
        if where == "pool":
            assert pool.wait_ready(60)
        out = list(pool.map(SPEC, items))
    finally:
        pool.close()
    assert [c for c, _, _ in out] == [0, 1, 2] and [jpg is None for _, jpg, _ in out] == [False, True, False]
    assert len(notes) == 1
    assert notes[0].startswith("rec.mcap: /camera/image/compressed message 7 (stamp 1234 ns): its JPEG header declares "
                               "20000x20000 px")


def test_ingest_refuses_frames_over_the_bound_names_them_and_goes_on(tmp_path):
    frames = [_jpeg(seed=i) for i in range(12)]
    frames[5] = claiming(frames[5], 20000, 20000)
    frames[8] = claiming(_png(), 65500, 65500)  # a PNG where a JPEG was announced
    path = _recording(tmp_path / "hostile", frames)
    t = time.perf_counter()
    report = ingest([path], tmp_path / "store", IngestOptions(image_size=32), progress=False)
    assert time.perf_counter() - t < 60
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == 10 and o.dropped_frames == 2, o
    named = [w for w in o.warnings if "refused before decoding" in w]
    assert len(named) == 2, o.warnings
    assert "message 5 (stamp" in named[0] and "20000x20000" in named[0] and str(path) in named[0]
    assert "message 8 (stamp" in named[1] and "PNG header declares 65500x65500" in named[1]
    sessions = pq.read_table(tmp_path / "store" / "tables" / "sessions").to_pylist()
    assert sessions[0]["frames_dropped_decode"] == 2
    assert validate_store(tmp_path / "store", deep=True) == []


# -- metadata.yaml with aliases ------------------------------------------------------------------------------
def test_a_billion_laughs_metadata_yaml_is_refused_by_name(tmp_path):
    bag = tmp_path / "bag"
    with open_recording(bag, "ros2-sqlite3") as rec:
        rec.tactile(1, np.zeros(20, np.float32))
        bag = Path(rec.path)
    meta = bag / "metadata.yaml"
    assert meta.is_file()
    meta.write_text(LAUGHS)
    code = ("import sys; from vtdata.readers import open_source; s = open_source(sys.argv[1]); "
            "print(sum(s.counts.values())); print('\\n'.join(s.stats.warnings))")
    try:  # in another process: the unfixed reader expands the aliases for minutes
        done = subprocess.run([sys.executable, "-c", code, str(bag)], capture_output=True, text=True, timeout=60,
                              cwd=Path(__file__).parents[1])
    except subprocess.TimeoutExpired:
        pytest.fail("a metadata.yaml of nested aliases hangs the reader")
    assert done.returncode == 0, done.stderr
    count, *warnings = done.stdout.splitlines()
    assert count == "1"  # the storage is read directly
    assert any(w.startswith(f"{meta}: unreadable") and "alias" in w for w in warnings), warnings


def test_metadata_yaml_anchors_without_aliases_still_read(tmp_path):
    bag = tmp_path / "bag"
    with open_recording(bag, "ros2-sqlite3") as rec:
        rec.tactile(1, np.zeros(20, np.float32))
        bag = Path(rec.path)
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("rosbag2_bagfile_information:", "rosbag2_bagfile_information: &info", 1))
    src = open_source(bag)
    assert not any("unreadable" in w for w in src.stats.warnings), src.stats.warnings


# -- VTDexManip pickles -----------------------------------------------------------------------------------------
def _tree(root: Path, n_png: int, pickle_bytes: bytes) -> Path:
    sid = "s_01"
    (root / "videos" / sid).mkdir(parents=True)
    for i in range(n_png):
        cv2.imwrite(str(root / "videos" / sid / f"{sid}_idx={i}.png"), np.full((40, 40, 3), 20 * i, np.uint8))
    (root / "tactile").mkdir()
    (root / "tactile" / f"{sid}.pkl").write_bytes(pickle_bytes)
    (root / "info").mkdir()
    (root / "info" / f"{sid}.json").write_text(json.dumps({"id": sid, "class_id": 1}))
    return root / "tactile" / f"{sid}.pkl"


def _grid(v: float = 0.1) -> list:
    return [[v] * 5 for _ in range(4)]


def test_a_pickle_too_large_for_its_frames_is_refused_unread(tmp_path, monkeypatch):
    # 5 frames' grids and 2 MB of padding: far below the absolute limit, far above what 5 grids take
    data = pickle.dumps([_grid() for _ in range(5)] + [[float(i) for i in range(200_000)]])
    pkl = _tree(tmp_path / "tree", 5, data)

    def never(*args, **kwargs):
        raise AssertionError("the pickle was unpickled")

    monkeypatch.setattr(vtdexmanip, "restricted_loads", never)
    report = vtdexmanip.import_vtdexmanip(tmp_path / "tree", tmp_path / "store", progress=False)
    (o,) = report.outcomes
    assert o.status == "failed" and str(pkl) in o.message and "refused unread" in o.message, o.message
    assert "5 PNG frames" in o.message and "\n" not in o.message


def test_a_pickle_declaring_far_more_grids_than_frames_is_refused_before_any_array(tmp_path, monkeypatch):
    shared = _grid()
    data = pickle.dumps([shared] * 20_000)  # one grid referenced 20 000 times: a small file
    assert len(data) < 64 << 10  # within the bound of a session's bytes (64 KB + 1 KB per accepted grid)
    pkl = _tree(tmp_path / "tree", 5, data)

    def never(*args, **kwargs):
        raise AssertionError("an array was made of the grids")

    monkeypatch.setattr(vtdexmanip, "grids_from", never)
    report = vtdexmanip.import_vtdexmanip(tmp_path / "tree", tmp_path / "store", progress=False)
    (o,) = report.outcomes
    assert o.status == "failed" and str(pkl) in o.message and "20000 grids" in o.message, o.message


def test_a_png_frame_declaring_a_huge_size_is_named(tmp_path):
    pkl = _tree(tmp_path / "tree", 4, pickle.dumps([_grid() for _ in range(4)]))
    frame = pkl.parents[1] / "videos" / "s_01" / "s_01_idx=2.png"
    frame.write_bytes(claiming(frame.read_bytes(), 30000, 30000))
    report = vtdexmanip.import_vtdexmanip(tmp_path / "tree", tmp_path / "store", progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == 3
    assert any(str(frame) in w and "30000x30000" in w for w in o.warnings), o.warnings


# -- vtdata validate ----------------------------------------------------------------------------------------------
@pytest.fixture()
def store(tmp_path):
    frames = [_jpeg(seed=i) for i in range(10)]
    paths = [_recording(tmp_path / f"rec{k}", frames[k:]) for k in range(3)]
    root = tmp_path / "store"
    report = ingest(paths, root, IngestOptions(image_size=32, val_fraction=0.4), progress=False)
    assert report.count("ingested") == 3
    assert validate_store(root) == []
    return root


def test_deep_passes_a_sound_store(store):
    assert validate_store(store, deep=True) == []


def test_deep_finds_a_changed_value_in_a_non_key_column(store):
    change_column_value(store)
    assert not any("tactile_raw" in p for p in validate_store(store))
    deep = validate_store(store, deep=True)
    assert any(p.startswith("shards/") and "tactile_raw.npy: differs from the frames table's tactile_raw" in p
               for p in deep), deep


def test_deep_finds_damaged_column_pages(store):
    name = zero_column_pages(store)  # inside tactile_raw's data page, not a key column
    assert validate_store(store) == []
    deep = validate_store(store, deep=True)
    assert deep and all("\n" not in p for p in deep)
    assert any(p.startswith(name) or "tactile_raw" in p for p in deep), deep


def test_deep_finds_a_damaged_jpeg_body(store):
    r = damage_jpeg_body(store)
    name = r["shard"]
    assert validate_store(store) == []
    deep = validate_store(store, deep=True)
    assert any(p.startswith(f"{name}: sample {r['key']}: jpg: ") for p in deep), deep


def test_a_shard_whose_split_is_swapped_in_the_manifest(store):
    name = swap_split(store)
    problems = validate_store(store)
    assert any(p.startswith(name) and "split" in p for p in problems), problems
    assert any(name in p for p in validate_store(store, deep=True))


def test_an_unknown_table_kind_is_one_line(store):
    doc = json.loads((store / "manifest.json").read_text())
    doc["tables"][0]["kind"] = "gossip"
    (store / "manifest.json").write_text(json.dumps(doc))
    (problem,) = validate_store(store)
    assert "unknown table kind 'gossip'" in problem and str(store / "manifest.json") in problem
    with pytest.raises(ManifestError) as info:
        vtdata.open(store)
    assert "\n" not in str(info.value) and "gossip" in str(info.value)


@pytest.mark.parametrize("content", [b"{not json", b"\x89\xff\x00binary"])
def test_a_manifest_that_is_not_json_is_named_in_one_line(store, content):
    (store / "manifest.json").write_bytes(content)
    with pytest.raises(ValueError) as info:
        vtdata.open(store)
    assert str(store / "manifest.json") in str(info.value) and "\n" not in str(info.value)
    (problem,) = validate_store(store)
    assert str(store / "manifest.json") in problem and "not valid JSON" in problem


def test_a_stale_temporary_manifest_is_reported(store):
    manifest = store / "manifest.json"
    stale, live = store / ".manifest.json.tmp-999999", store / ".manifest.json.tmp-999998"
    stale.write_text("{}")
    live.write_text("{}")
    t = manifest.stat().st_mtime_ns
    os.utime(stale, ns=(t - 10**9, t - 10**9))
    os.utime(live, ns=(t + 10**9, t + 10**9))  # a run replacing the manifest now
    (problem,) = validate_store(store)
    assert problem.startswith(stale.name) and "stale" in problem


def test_validate_deep_on_the_command_line(store, capsys):
    assert cli_main(["validate", "--deep", str(store)]) == 0
    assert "deep" in capsys.readouterr().out
    doc = json.loads((store / "manifest.json").read_text())
    name = doc["shards"][0]["name"]
    data = bytearray((store / name).read_bytes())
    r = next(r for r in pq.read_table(store / "tables" / "frames").to_pylist() if r["shard"] == name)
    mid = r["image_offset"] + r["image_bytes"] // 2
    data[mid : mid + 40] = b"\xff" * 40
    (store / name).write_bytes(bytes(data))
    _resync(store, name)
    assert cli_main(["validate", str(store)]) == 0
    assert cli_main(["validate", "--deep", str(store)]) == 1
    err = capsys.readouterr().err
    assert f"{name}: sample" in err and "jpg" in err
