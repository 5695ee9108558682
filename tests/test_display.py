"""Views of a dataset: the session figure, the hand diagram, Jupyter HTML and ``vtdata info``."""

from __future__ import annotations

import base64
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import cv2  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402

import vtdata  # noqa: E402
from vtdata import display, plot  # noqa: E402
from vtdata.cli import main  # noqa: E402
from vtdata.ingest.options import IngestOptions  # noqa: E402
from vtdata.ingest.run import ingest  # noqa: E402
from vtdata.layout import load_layout  # noqa: E402
from vtdata.synth import SynthConfig, damage, synth_session  # noqa: E402


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Three small sessions: one clean, one with NaN tactile messages (dropped at ingest), one truncated."""
    tmp = tmp_path_factory.mktemp("display")
    small = SynthConfig(seconds=2.0, width=160, height=120)
    paths = [
        synth_session(tmp / "clean", "mcap", seed=40, task="bottle_cap", cfg=small, keep_truth=False).path,
        synth_session(tmp / "nan", "mcap", seed=41, task="lever", cfg=SynthConfig(seconds=2.0, width=160, height=120,
                      damage="nan"), keep_truth=False).path,
        # Large enough for more than one MCAP chunk, so the cut leaves complete messages to recover.
        synth_session(tmp / "cut", "mcap", seed=42, task="faucet", cfg=SynthConfig(seconds=3.0, width=320, height=240),
                      keep_truth=False).path,
    ]
    damage.truncate(Path(paths[-1]), fraction=0.8)
    report = ingest(paths, tmp / "store", IngestOptions(image_size=64), progress=False)
    assert report.count("ingested") == 3, [o.message for o in report.outcomes]
    return tmp / "store"


@pytest.fixture(scope="module")
def ds(store):
    d = vtdata.open(store)
    yield d
    d.close()


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _frames_tactile(ds, sid) -> np.ndarray:
    f = ds.frames(["frame_index", "tactile"], filter={"session": sid}, pandas=True).sort_values("frame_index")
    return np.stack(f.tactile.to_numpy()).astype(np.uint8)


def _busiest(ds) -> str:
    return max(ds.sessions.index, key=lambda s: int(np.abs(np.diff(_frames_tactile(ds, s).astype(int), axis=0)).sum()))


# -- plot.session --------------------------------------------------------------------------------------------
def test_session_figure_shows_frames_hands_and_raster(ds):
    sid = _busiest(ds)
    tac = _frames_tactile(ds, sid)
    n = len(tac)
    fig = plot.session(ds, sid, frames=5)
    assert isinstance(fig, matplotlib.figure.Figure)
    picked = [int(round(v)) for v in np.linspace(0, n - 1, 5)]
    gids = [a.get_gid() for a in fig.axes]
    assert sorted(gids) == sorted([f"thumbnail-{i}" for i in picked] + [f"hand-{i}" for i in picked] + ["raster"])
    axes = {a.get_gid(): a for a in fig.axes}

    # The raster is exactly the frames' binary tactile, sensors x frames, sensor names on y.
    raster = axes["raster"]
    im = next(i for i in raster.get_images() if i.get_gid() == "raster")
    np.testing.assert_array_equal(np.asarray(im.get_array()), tac.T)
    assert [t.get_text() for t in raster.get_yticklabels()] == ds.layout.names
    # Onsets: every 0 -> 1 step, drawn at the left edge of the onset frame.
    onset = next(c for c in raster.collections if c.get_gid() == "onsets")
    expected = [(f, s) for f, s in zip(*np.nonzero(np.diff(tac.astype(int), axis=0) == 1))]
    got = sorted((int(round(x + 0.5)) - 1, int(round(y))) for x, y in onset.get_offsets())
    assert got == sorted((int(f), int(s)) for f, s in expected) and got
    # Dashed lines at the thumbnail frames.
    xs = sorted(line.get_xdata()[0] for line in raster.get_lines() if line.get_linestyle() == "--")
    assert xs == picked

    # Thumbnails are the stored images; hand diagrams fill that frame's pads.
    for i in picked:
        np.testing.assert_array_equal(axes[f"thumbnail-{i}"].get_images()[0].get_array(), ds.image(sid, i))
        filled = {p.get_gid() for p in axes[f"hand-{i}"].patches
                  if p.get_gid() and p.get_facecolor() == to_rgba(plot.CONTACT_COLOR)}
        assert filled == {ds.layout.names[k] for k in np.flatnonzero(tac[i])}
    title = fig._suptitle.get_text()
    row = ds.sessions.loc[sid]
    assert sid in title and row.task in title and f"{row.duration_s:.2f} s" in title
    fig.savefig(io.BytesIO(), format="png", dpi=50)  # renders (secondary time axis included)


def test_session_figure_in_a_given_axes_and_given_frames(ds):
    sid = ds.sessions.index[0]
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 6))
    out = plot.session(ds, sid, frames=[0, 3], ax=right)
    assert out is fig and right not in fig.axes and left in fig.axes
    assert {a.get_gid() for a in fig.axes} >= {"thumbnail-0", "thumbnail-3", "hand-0", "hand-3", "raster"}
    with pytest.raises(IndexError, match="out of range"):
        plot.session(ds, sid, frames=[10_000])
    with pytest.raises(KeyError, match="unknown session"):
        plot.session(ds, "nope")


# -- hand_diagram --------------------------------------------------------------------------------------------
def test_hand_diagram_fills_exactly_the_pads_in_contact():
    layout = load_layout()
    rng = np.random.default_rng(0)
    contacts = (rng.random(len(layout)) < 0.4).astype(np.uint8)
    fig, ax = plt.subplots()
    patches = plot.hand_diagram(ax, contacts, layout)
    assert list(patches) == layout.names
    for s, on in zip(layout.sensors, contacts):
        p = patches[s.name]
        assert p.get_gid() == s.name and p in ax.patches
        assert p.get_facecolor() == to_rgba(plot.CONTACT_COLOR if on else "white")
        assert p.center == (s.grid[1], -s.grid[0])  # glove grid: column -> x, row (distal on top) -> -y
    assert patches["palm"].radius > patches["lf_distal"].radius

    # Continuous values through a colormap (attention weights), and a wrong length rejected.
    values = np.linspace(0, 1, len(layout))
    patches = plot.hand_diagram(ax, values, layout, cmap="viridis")
    cmap = matplotlib.colormaps["viridis"]
    assert patches["palm"].get_facecolor() == pytest.approx(cmap(1.0))
    assert patches["lf_distal"].get_facecolor() == pytest.approx(cmap(0.0))
    with pytest.raises(ValueError, match="expected 20 values"):
        plot.hand_diagram(ax, np.zeros(5), layout)


# -- HTML --------------------------------------------------------------------------------------------------
class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images: list[dict] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs))


def _decode(src: str) -> tuple[str, np.ndarray]:
    m = re.fullmatch(r"data:image/(jpeg|png);base64,([A-Za-z0-9+/=]+)", src)
    assert m, src[:60]
    img = cv2.imdecode(np.frombuffer(base64.b64decode(m[2], validate=True), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.size
    return m[1], img


def test_dataset_html_lists_every_session_and_the_counts(ds):
    text = ds._repr_html_()
    assert text == display.dataset_html(ds)
    s = ds.sessions
    assert f"{len(s)} sessions, {int(s.n_frames.sum())} frames" in text
    for sid, row in s.iterrows():
        assert sid in text and f"<td style=\"{display._CELL}\">{int(row.n_frames)}</td>" in text
    truncated = s[s.truncated]
    assert len(truncated) == 1 and "truncated" in text
    for task in ("bottle_cap", "lever", "faucet"):
        assert task in text
    assert "train" in text and str(ds.stores[0].root) in text
    assert len(text) < 20_000
    limited = display.dataset_html(ds, max_sessions=1)
    assert "and 2 more sessions" in limited


def test_session_html_has_thumbnails_and_raster(ds):
    sid = ds.sessions.index[1]
    view = ds.session(sid)
    text = view._repr_html_()
    assert text == display.session_html(ds, sid)
    row = ds.sessions.loc[sid]
    assert sid in text and row.task in text and str(int(row.n_frames)) in text
    parser = _Images()
    parser.feed(text)
    kinds = [_decode(img["src"]) for img in parser.images]
    jpegs = [img for kind, img in kinds if kind == "jpeg"]
    pngs = [img for kind, img in kinds if kind == "png"]
    assert len(jpegs) == 8 and len(pngs) == 1
    assert all(img.shape[0] <= display.THUMB_PX for img in jpegs)
    assert pngs[0].shape[1] > 300  # the raster
    assert len(text) < 150_000
    r = repr(view)
    assert sid in r and f"{int(row.n_frames)} frames" in r and row.task in r
    assert view.frames(["frame_index"]).shape[0] == int(row.n_frames)
    assert view.image(0).shape == (64, 64, 3)
    with pytest.raises(KeyError, match="unknown session"):
        ds.session("nope")


def test_large_thumbnails_are_downscaled():
    kind, img = _decode(display.jpeg_data_uri(np.zeros((480, 640, 3), np.uint8), height=96))
    assert kind == "jpeg" and img.shape == (96, 128, 3)


# -- vtdata info -------------------------------------------------------------------------------------------
def test_info_prints_the_summary(store, ds, capsys):
    assert main(["info", str(store)]) == 0
    out = capsys.readouterr().out
    s = ds.sessions
    assert re.search(rf"^sessions\s+{len(s)}$", out, re.M)
    assert re.search(rf"^frames\s+{int(s.n_frames.sum())}$", out, re.M)
    stats = ds.stats()
    lines = {line.split()[0]: line for line in out.splitlines() if line.strip()}
    for sid, row in s.iterrows():
        cells = lines[sid].split()
        assert cells[1] == row.task and int(cells[3]) == row.n_frames
        assert ("truncated" in cells) == bool(row.truncated)
        assert int(cells[-2]) == row.messages_dropped
    assert s.messages_dropped.max() > 0 and s.truncated.sum() == 1
    for name, freq in stats["activation_frequency"].items():
        cells = lines[name].split()
        assert cells[1] == f"{100 * freq:.1f}"
        seg = stats["contact_segments_s"][name]
        assert int(cells[-3]) == len(seg)
        if len(seg):
            assert cells[-2] == f"{np.median(seg):.2f}" and cells[-1] == f"{np.percentile(seg, 90):.2f}"
        else:
            assert cells[-2:] == ["-", "-"]


def test_info_over_two_stores_and_without_sensors(store, capsys):
    assert main(["info", str(store), str(store), "--no-sensors", "--max-sessions", "2"]) == 0
    out = capsys.readouterr().out
    # the same store given twice is read once (its sessions are not counted twice)
    assert out.count(str(store)) == 1 and "sessions    3\n" in out
    assert "sensors (" not in out and "more sessions" in out


def test_info_rejects_what_is_not_a_store(tmp_path, capsys):
    assert main(["info", str(tmp_path)]) == 1
    assert "not a vtdex store" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "missing")]) == 1
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "manifest.json").write_text("{")
    assert main(["info", str(tmp_path)]) == 1
    assert "not valid JSON" in capsys.readouterr().err
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something else"}))
    assert main(["info", str(tmp_path)]) == 1
    assert "vtdata info:" in capsys.readouterr().err
