"""vtdata import-vtdexmanip: the prior work's released layout into a sound store; untrusted pickles refused."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import tarfile

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from vtdata.cli import main
from vtdata.importers import pickles, vtdexmanip
from vtdata.importers.vtdexmanip import load_grids, restricted_loads
from vtdata.layout import load_layout
from vtdata.store.validate import validate_store
from vtdata.tasks import task_info

LAYOUT = load_layout("glove20")
MF_MIDDLE, PALM = 0.77, 0.55  # distinctive values of grid cells [1][2] and [3][4]


def _grids(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        g = rng.uniform(0.0, 0.15, (4, 5))  # below the 0.2 threshold
        g[1][2] = MF_MIDDLE + i / 1000
        g[3][4] = PALM + i / 1000
        g[0][0] = 0.3 if i % 2 else 0.1  # lf_distal toggles contact
        out.append([[float(v) for v in row] for row in g])  # plain lists of floats only
    return out


def _png(i: int) -> np.ndarray:
    img = np.zeros((90, 120, 3), np.uint8)
    img[:] = (10 * i) % 250  # brightness tells which frame it came from
    cv2.circle(img, (60, 45), 20, (0, 0, 255), -1)
    return img


def _session(root, sid: str, n_png: int, n_grids: int, class_id: int, fps=None, info_name=None, seed=0,
             pickle_bytes: bytes | None = None):
    vdir = root / "videos" / sid
    vdir.mkdir(parents=True, exist_ok=True)
    for i in range(n_png):
        assert cv2.imwrite(str(vdir / f"{sid}_idx={i}.png"), _png(i))
    (root / "tactile").mkdir(exist_ok=True)
    data = pickle.dumps(_grids(n_grids, seed)) if pickle_bytes is None else pickle_bytes
    (root / "tactile" / f"{sid}.pkl").write_bytes(data)
    (root / "info").mkdir(exist_ok=True)
    info = {"id": sid, "class_id": class_id}
    if fps:
        info["fps"] = fps
    (root / "info" / (info_name or f"{sid}.json")).write_text(json.dumps(info))


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("vtdexmanip")
    _session(root, "bottle_01", 12, 12, 3, info_name="meta_a.json", seed=1)  # idx=10, 11 sort after 9
    _session(root, "faucet_02", 10, 8, 5, seed=2)  # fewer grids than PNGs: 8 frames
    _session(root, "lever_03", 9, 10, 7, fps=15, seed=3)  # fewer PNGs than grids; 15 fps
    return root


def _digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _tables(store):
    sessions = pq.read_table(store / "tables" / "sessions").to_pylist()
    frames = pq.read_table(store / "tables" / "frames").to_pylist()
    return {s["object"]: s for s in sessions}, frames


@pytest.fixture(scope="module")
def imported(tree, tmp_path_factory):
    store = tmp_path_factory.mktemp("store") / "s"
    rc = main(["import-vtdexmanip", str(tree), "--out", str(store), "--no-progress"])
    return store, rc


def test_import_gives_a_sound_store(imported, capsys):
    store, rc = imported
    assert rc == 0
    assert validate_store(store) == []
    sessions, frames = _tables(store)
    assert set(sessions) == {"class-3", "class-5", "class-7"}
    counts = {obj: sum(f["session_id"] == s["session_id"] for f in frames) for obj, s in sessions.items()}
    assert counts == {"class-3": 12, "class-5": 8, "class-7": 9}  # min(#PNGs, #grids)
    for s in sessions.values():
        assert re.fullmatch(r"[0-9a-f]{16}", s["session_id"])
        assert s["source_sha256"].startswith(s["session_id"]) and len(s["source_sha256"]) == 64
        assert (s["source_format"], s["kind"], s["layout"]) == ("vtdexmanip", "glove", "glove20")
        assert s["task"] is None and s["task_id"] is None and s["split"] in ("train", "val")
        assert (s["image_height"], s["image_width"]) == (224, 224)
    assert sessions["class-5"]["frames_dropped_sync"] == 2 and sessions["class-7"]["n_tactile"] == 10


def test_grid_cells_follow_the_layout_and_are_binarised(imported):
    store, _ = imported
    sessions, frames = _tables(store)
    mf, palm, lf = LAYOUT.index("mf_middle"), LAYOUT.index("palm"), LAYOUT.index("lf_distal")
    sid = sessions["class-3"]["session_id"]
    rows = sorted((f for f in frames if f["session_id"] == sid), key=lambda f: f["frame_index"])
    for i, f in enumerate(rows):
        assert f["tactile_raw"][mf] == pytest.approx(MF_MIDDLE + i / 1000, abs=1e-6)
        assert f["tactile_raw"][palm] == pytest.approx(PALM + i / 1000, abs=1e-6)
        expected = np.zeros(20, np.uint8)
        expected[[mf, palm]] = 1
        expected[lf] = i % 2
        assert f["tactile"] == expected.tolist()  # threshold 0.2 on the normalised values
        assert f["timestamp_ns"] == i * 33_333_333
    fps15 = sorted(f["timestamp_ns"] for f in frames if f["session_id"] == sessions["class-7"]["session_id"])
    assert fps15 == [i * 66_666_667 for i in range(9)]


def test_shard_samples_match_the_tables_and_frames_sort_numerically(imported):
    store, _ = imported
    sessions, frames = _tables(store)
    by_key = {f["key"]: f for f in frames}
    sid = sessions["class-3"]["session_id"]
    seen = 0
    for shard in sorted((store / "shards").glob("*.tar")):
        with tarfile.open(shard) as tar:
            for m in tar.getmembers():
                key, ext = m.name.split(".", 1)
                row, data = by_key[key], tar.extractfile(m).read()
                if ext == "tactile_raw.npy":
                    assert np.load(io.BytesIO(data)).tolist() == pytest.approx(row["tactile_raw"])
                elif ext == "tactile.npy":
                    assert np.load(io.BytesIO(data)).tolist() == row["tactile"]
                elif ext == "jpg" and row["session_id"] == sid:
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                    assert img.shape == (224, 224, 3)
                    # a corner pixel keeps the frame's brightness: frame 10 is idx=10, not idx=2 (lexical order)
                    assert abs(int(img[5, 5, 0]) - (10 * row["frame_index"]) % 250) <= 4
                    seen += 1
    assert seen == 12


def test_second_import_skips_everything_and_changes_no_byte(imported, tree, capsys):
    store, _ = imported
    before = _digest(store)
    capsys.readouterr()
    assert main(["import-vtdexmanip", str(tree), "--out", str(store), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "0 imported, 3 already present, 0 repaired, 0 failed" in out
    assert _digest(store) == before


def test_threshold_and_task_options(tree, tmp_path):
    store = tmp_path / "s"
    assert main(["import-vtdexmanip", str(tree), "--out", str(store), "--no-progress", "--threshold", "0.6",
                 "--task", "faucet"]) == 0
    sessions, frames = _tables(store)
    assert {s["task"] for s in sessions.values()} == {"faucet"}
    assert {f["task_id"] for f in frames} == {task_info("faucet").id}
    mf, palm = LAYOUT.index("mf_middle"), LAYOUT.index("palm")
    for f in frames:
        assert f["tactile"][mf] == 1 and f["tactile"][palm] == 0 and sum(f["tactile"]) == 1


# -- hostile pickles --------------------------------------------------------------------------------------
class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _refused(tmp_path, data: bytes, name="hostile.pkl") -> str:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(ValueError) as info:
        load_grids(path, LAYOUT)
    assert str(path) in str(info.value)
    return str(info.value)


def test_reduce_payload_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    msg = _refused(tmp_path, pickle.dumps(_Evil(marker)))
    assert "refused" in msg and "system" in msg
    assert not marker.exists()
    # the same by hand in protocol 0 (GLOBAL opcode), and a builtins global
    msg = _refused(tmp_path, f"cos\nsystem\n(S'touch {marker}'\ntR.".encode())
    assert "os.system" in msg and not marker.exists()
    assert "builtins.eval" in _refused(tmp_path, pickle.dumps(eval))


def test_numpy_array_is_refused_with_a_clear_message(tmp_path):
    msg = _refused(tmp_path, pickle.dumps(np.zeros((3, 4, 5))))
    assert "global numpy" in msg and "tolist()" in msg


@pytest.mark.parametrize("payload, found", [
    ({"tactile": [[0.0] * 5] * 4}, "found dict"),
    ("[[0.0]]", "found str"),
    (42, "found int"),
    ([[[0.0] * 5] * 3], "grid 0: expected 4 rows of 5 numbers, found list of length 3"),
    ([[[0.0] * 5] * 4, [[0.0] * 6] * 4], "grid 1 row 0: expected 5 numbers, found list of length 6"),
    ([[[0.0] * 5] * 3 + [[0.0, 0.0, "x", 0.0, 0.0]]], "grid 0 cell [3][2]: expected a number, found str"),
    ([[[0.0] * 5] * 3 + [[0.0, 0.0, True, 0.0, 0.0]]], "expected a number, found bool"),
    ([[[0.0] * 5] * 3 + [[0.0, 0.0, None, 0.0, 0.0]]], "expected a number, found NoneType"),
    ([[[0.0] * 5] * 3 + [[0.0, float("nan"), 0.0, 0.0, 0.0]]], "grid 0 cell [3][1]: nan is not a finite"),
    ([[[0.0] * 5] * 3 + [[0.0, 10**400, 0.0, 0.0, 0.0]]], "too large"),
])
def test_wrong_structures_are_refused_naming_the_file(tmp_path, payload, found):
    assert found in _refused(tmp_path, pickle.dumps(payload))


def test_broken_persistent_and_oversized_pickles_are_refused(tmp_path, monkeypatch):
    assert "not a readable pickle" in _refused(tmp_path, b"definitely not a pickle")
    assert "not a readable pickle" in _refused(tmp_path, pickle.dumps(_grids(3, 0))[:-10])

    class P(pickle.Pickler):
        def persistent_id(self, obj):
            return "ext" if isinstance(obj, float) else None

    buf = io.BytesIO()
    P(buf).dump(_grids(1, 0))
    assert "persistent id" in _refused(tmp_path, buf.getvalue())
    monkeypatch.setattr(vtdexmanip, "MAX_PICKLE_BYTES", 100)
    assert "limit" in _refused(tmp_path, pickle.dumps(_grids(5, 0)))
    monkeypatch.setattr(vtdexmanip, "MAX_PICKLE_BYTES", 256 << 20)
    monkeypatch.setattr(pickles, "MAX_GRIDS", 4)
    assert "more than the limit of 4 frames" in _refused(tmp_path, pickle.dumps(_grids(5, 0)))
    assert restricted_loads(pickle.dumps([1, 2.5, None, True, (3,)]), "x") == [1, 2.5, None, True, (3,)]


def test_malformed_sessions_fail_and_the_others_go_on(tmp_path, capsys):
    root = tmp_path / "tree"
    marker = tmp_path / "pwned"
    _session(root, "good", 4, 4, 1)
    _session(root, "evil", 4, 4, 2, pickle_bytes=pickle.dumps(_Evil(marker)))
    _session(root, "shape", 4, 4, 3, pickle_bytes=pickle.dumps([[[0.0] * 4] * 4] * 4))
    _session(root, "nopng", 0, 4, 4)
    (root / "videos" / "nopng").rmdir()
    _session(root, "noinfo", 3, 3, 5)
    (root / "info" / "noinfo.json").unlink()
    _session(root, "nopickle", 3, 3, 6)
    (root / "tactile" / "nopickle.pkl").unlink()
    (root / "info" / "broken.json").write_text("{not json")
    (root / "info" / "escape.json").write_text(json.dumps({"id": "../../etc", "class_id": 1}))
    store = tmp_path / "store"
    assert main(["import-vtdexmanip", str(root), "--out", str(store), "--no-progress"]) == 1
    out, err = capsys.readouterr()
    assert "1 imported, 0 already present, 0 repaired, 7 failed" in out
    assert not marker.exists()
    tac, vid, info = root / "tactile", root / "videos", root / "info"
    for expected in [f"{tac / 'evil.pkl'}: refused: the pickle needs the global",
                     f"{tac / 'shape.pkl'}: grid 0 row 0: expected 5 numbers, found list of length 4",
                     f"{vid / 'nopng'}: missing PNG folder", f"{tac / 'noinfo.pkl'}: no info/*.json gives the id",
                     f"{tac / 'nopickle.pkl'}: missing", f"{info / 'broken.json'}: not valid JSON",
                     f"{info / 'escape.json'}: id '../../etc' is not a safe file name"]:
        assert expected in err
    assert validate_store(store) == []
    sessions, frames = _tables(store)
    assert list(sessions) == ["class-1"] and len(frames) == 4
