"""Names from data never become paths of their own: session ids checked where a store is read and written,
and every per-session file written under a sanitised name (``vtdata.names``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import vtdata
from benchmarks._hostile import rename_session as _rename_session
from tests.cli import run as run_cli
from tests.test_hostile_inputs import _jpeg, _recording
from vtdata.dataset import StoreError
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.names import BadName, check_session_id, path_name
from vtdata.store.validate import validate_store

ROOT = Path(__file__).resolve().parents[1]
HOSTILE = ["../../escaped", "/tmp/absolute", "a\x00b", "x" * 5000, "séance-ü", "..", ".hidden", "a/b", "a.b", ""]


def test_path_name_keeps_plain_names_and_sanitises_the_rest():
    assert path_name("3fa2c1d0e9b84a17") == "3fa2c1d0e9b84a17"
    assert path_name("class-3_a") == "class-3_a"
    names = [path_name(n) for n in HOSTILE]
    for n in names:
        assert re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}", n), n
    assert len(set(names)) == len(names)  # no two names share a path
    assert path_name("x" * 5000) != path_name("x" * 4999)


@pytest.mark.parametrize("sid", HOSTILE)
def test_check_session_id_refuses_what_could_name_another_file(sid):
    with pytest.raises(BadName, match="is not a valid session id"):
        check_session_id(sid, "here")


@pytest.fixture()
def store(tmp_path) -> Path:
    paths = [_recording(tmp_path / f"rec{k}", [_jpeg(seed=k * 10 + i) for i in range(6)]) for k in range(2)]
    root = tmp_path / "store"
    assert ingest(paths, root, IngestOptions(image_size=32), progress=False).count("ingested") == 2
    return root


@pytest.mark.parametrize("sid", ["../../escaped", "/tmp/vtdex-absolute", "a\x00b", "é" * 300])
def test_a_store_whose_session_id_is_a_path_is_refused_where_it_is_read(store, sid):
    _rename_session(store, sid)
    with pytest.raises(StoreError, match="is not a valid session id"):
        vtdata.open(store).sessions  # noqa: B018
    with pytest.raises(ValueError, match="is not a valid session id"):
        vtdata.open(store).frames(columns=["session_id"])
    assert any("is not a valid session id" in p for p in validate_store(store))


def test_vtmae_attention_on_a_tampered_store_writes_nothing_outside_out(store, tmp_path):
    from vtmae.checkpoint import mark_latest, save_checkpoint
    from vtmae.model import FusionMAE, make_config

    cfg = make_config("tiny", image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2,
                      decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)
    run = tmp_path / "mae"
    mark_latest(run, save_checkpoint(run / "checkpoints" / "step_00000001", FusionMAE(cfg), cfg))
    work = tmp_path / "deep" / "er"
    work.mkdir(parents=True)
    before = set(tmp_path.rglob("*"))
    _rename_session(store, "../../escaped")
    after_tamper = set(tmp_path.rglob("*"))
    r = run_cli("vtmae", "attention", "--checkpoint", run, "--data", store, "--out", work / "out")
    assert r.returncode != 0 and "is not a valid session id" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert set(tmp_path.rglob("*")) - after_tamper <= {p for p in tmp_path.rglob("*") if work / "out" in p.parents
                                                       or p == work / "out"}
    assert not (tmp_path / "escaped").exists() and before <= after_tamper


def test_attention_export_puts_every_session_in_its_own_folder_under_out(tmp_path):
    from tests.test_attention import small_model
    from vtmae.attention import export, ipl_attention_maps

    n = len(HOSTILE)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8)
    tactile = rng.integers(0, 2, (n, 20), dtype=np.uint8)
    maps = ipl_attention_maps(small_model(), frames, tactile)
    maps.session_id = np.array(HOSTILE, dtype=object).astype(str)
    maps.frame_index = np.zeros(n, np.int64)
    maps.timestamps_ns = np.arange(n, dtype=np.int64)
    maps.contact, maps.frames = tactile, frames
    out = tmp_path / "a" / "out"
    written = export(maps, out)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert files and all(out in p.parents for p in files)
    folders = {Path(e["grid"]).parent for e in written["sessions"].values()}
    assert len(folders) == n and all(f.parent == out for f in folders)
