"""Views of a dataset for Jupyter (HTML) and the summaries that ``vtdata info`` prints.

``dataset_html`` and ``session_html`` return self-contained HTML: tables, thumbnails as inline base64
JPEG and the tactile raster as an inline PNG, kept small (thumbnails ~96 px). ``Dataset._repr_html_``
and ``Dataset.session(id)`` (a :class:`SessionView`) delegate here.
"""

from __future__ import annotations

import base64
import html
import io

import numpy as np

THUMB_PX = 96
MAX_SESSION_ROWS = 50

_TABLE = "border-collapse:collapse;font-size:12px;margin:4px 0"
_CELL = "padding:2px 8px;border-bottom:1px solid #ddd;text-align:left"


# -- summaries (shared with vtdata info) -------------------------------------------------------------------
def summary(ds) -> dict:
    """Stores, sessions, frames, recorded duration, and sessions/frames per split, task and kind."""
    s = ds.sessions
    out = {"stores": [str(st.root) for st in ds.stores], "layout": ds.layout.id, "sessions": int(len(s)),
           "frames": 0, "duration_s": 0.0, "splits": {}, "tasks": {}, "kinds": {}, "image_sizes": []}
    if not len(s):
        return out
    t = s.assign(_n=s.n_frames.fillna(0).astype(int), _d=s.duration_s.fillna(0).astype(float))
    out["frames"] = int(t._n.sum())
    out["duration_s"] = float(t._d.sum())
    for key, col in (("splits", "split"), ("tasks", "task"), ("kinds", "kind")):
        out[key] = {str(k): {"sessions": int(len(g)), "frames": int(g._n.sum()), "duration_s": float(g._d.sum())}
                    for k, g in t.groupby(t[col].fillna("-").astype(str), sort=True)}
    sizes = t[["image_width", "image_height"]].dropna().astype(int).drop_duplicates()
    out["image_sizes"] = [f"{w}x{h}" for w, h in sizes.itertuples(index=False)]
    return out


def session_rows(ds) -> list[dict]:
    """One row per session: id, task, split, frames, duration, flags and dropped counts."""
    rows = []
    many = len(ds.stores) > 1
    for sid, r in ds.sessions.iterrows():
        flags = [name for name in ("truncated", "repaired") if bool(r.get(name))]
        row = {
            "session": sid, "task": _str(r.get("task")), "split": _str(r.get("split")),
            "frames": _int(r.get("n_frames")), "duration_s": round(float(r.get("duration_s") or 0.0), 2),
            "tactile": _int(r.get("n_tactile")),
            "flags": ",".join(flags) or "-",
            "dropped_frames": _int(r.get("frames_dropped_decode")) + _int(r.get("frames_dropped_sync")),
            "dropped_msgs": _int(r.get("messages_dropped")),
            "lost_msgs": _int(r.get("messages_lost")),
        }
        if many:
            row["store"] = _str(r.get("store"))
        rows.append(row)
    return rows


def format_duration(seconds: float) -> str:
    seconds = float(seconds)
    if seconds < 120:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


def counts_text(groups: dict) -> str:
    """``{name: {"sessions", "frames"}}`` as ``train 2 sessions / 180 frames, val ...``."""
    return ", ".join(f"{k} {v['sessions']} session{'s' if v['sessions'] != 1 else ''} / {v['frames']} frames"
                     for k, v in groups.items()) or "-"


# -- HTML ------------------------------------------------------------------------------------------------
def dataset_html(ds, max_sessions: int = MAX_SESSION_ROWS) -> str:
    """A summary table of the dataset and a per-session table (the first ``max_sessions`` rows)."""
    sm = summary(ds)
    head = [
        ("stores", "<br>".join(html.escape(p) for p in sm["stores"])),
        ("sessions", str(sm["sessions"])),
        ("frames", str(sm["frames"])),
        ("duration", format_duration(sm["duration_s"])),
        ("splits", html.escape(counts_text(sm["splits"]))),
        ("tasks", html.escape(counts_text(sm["tasks"]))),
        ("layout", html.escape(sm["layout"])),
        ("image size", html.escape(", ".join(sm["image_sizes"]) or "-")),
    ]
    rows = session_rows(ds)
    more = len(rows) - max_sessions
    parts = [
        '<div class="vtdex-dataset">',
        f"<b>vtdex Dataset</b>: {sm['sessions']} sessions, {sm['frames']} frames, {format_duration(sm['duration_s'])}",
        _kv_table(head),
        _rows_table(rows[:max_sessions]),
    ]
    if more > 0:
        parts.append(f"<i>... and {more} more sessions (see <code>ds.sessions</code>)</i>")
    parts.append("</div>")
    return "\n".join(parts)


def session_html(ds, session_id: str, thumbnails: int = 8, thumb_px: int = THUMB_PX) -> str:
    """A session: summary table, a strip of evenly spaced thumbnails (inline JPEG) and its tactile raster
    (inline PNG)."""
    from vtdata.plot import pick_frames, session_tactile

    r = ds._session_row(session_id)
    ts, tac = session_tactile(ds, session_id)
    picked = pick_frames(len(tac), thumbnails) if len(tac) else []
    t0 = int(ts[0]) if len(ts) else 0
    flags = [name for name in ("truncated", "repaired") if bool(r.get(name))]
    head = [
        ("session", html.escape(session_id)),
        ("task", html.escape(_str(r.get("task")))),
        ("object / subject", html.escape(f"{_str(r.get('object'))} / {_str(r.get('subject'))}")),
        ("kind / split", html.escape(f"{_str(r.get('kind'))} / {_str(r.get('split'))}")),
        ("frames", str(_int(r.get("n_frames")))),
        ("duration", format_duration(float(r.get("duration_s") or 0.0))),
        ("tactile / joint samples", f"{_int(r.get('n_tactile'))} / {_int(r.get('n_joints'))}"),
        ("image size", f"{_int(r.get('image_width'))}x{_int(r.get('image_height'))}"),
        ("flags", ", ".join(flags) or "-"),
        ("dropped frames (decode / sync)",
         f"{_int(r.get('frames_dropped_decode'))} / {_int(r.get('frames_dropped_sync'))}"),
        ("messages dropped / lost / reordered",
         f"{_int(r.get('messages_dropped'))} / {_int(r.get('messages_lost'))} / {_int(r.get('messages_reordered'))}"),
        ("source", html.escape(f"{_str(r.get('source_path'))} ({_str(r.get('source_format'))})")),
    ]
    strip = []
    for i in picked:
        src = jpeg_data_uri(ds.image(session_id, i), thumb_px)
        label = f"{i} &middot; {(int(ts[i]) - t0) / 1e9:.2f} s &middot; {int(tac[i].sum())} pads"
        strip.append(f'<figure style="display:inline-block;margin:2px;text-align:center">'
                     f'<img src="{src}" height="{thumb_px}" alt="frame {i}" title="frame {i}">'
                     f'<figcaption style="font-size:10px">{label}</figcaption></figure>')
    parts = ['<div class="vtdex-session">', f"<b>Session {html.escape(session_id)}</b>", _kv_table(head)]
    if strip:
        parts.append('<div class="vtdex-thumbnails">' + "".join(strip) + "</div>")
        parts.append(f'<img class="vtdex-raster" src="{raster_data_uri(ds, tac, ts, picked)}" '
                     f'alt="tactile raster of {html.escape(session_id)}">')
    parts.append("</div>")
    return "\n".join(parts)


def jpeg_data_uri(rgb: np.ndarray, height: int = THUMB_PX, quality: int = 85) -> str:
    """An RGB image (downscaled to ``height`` when taller) as a ``data:image/jpeg;base64`` URI."""
    import cv2

    img = np.ascontiguousarray(rgb)
    if img.shape[0] > height:
        w = max(1, int(round(img.shape[1] * height / img.shape[0])))
        img = cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("could not encode a thumbnail as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def raster_data_uri(ds, tactile: np.ndarray, timestamps_ns: np.ndarray, marks=(), dpi: int = 80) -> str:
    """The tactile raster as a ``data:image/png;base64`` URI, drawn off pyplot (no global figure state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from vtdata.plot import tactile_raster

    fig = Figure(figsize=(7.5, 3.4), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    tactile_raster(ax, tactile, ds.layout, timestamps_ns=timestamps_ns, marks=marks, fontsize=6)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _kv_table(items: list[tuple[str, str]]) -> str:
    body = "".join(f'<tr><th style="{_CELL};font-weight:600">{k}</th><td style="{_CELL}">{v}</td></tr>'
                   for k, v in items)
    return f'<table style="{_TABLE}">{body}</table>'


def _rows_table(rows: list[dict]) -> str:
    if not rows:
        return "<i>no sessions</i>"
    cols = list(rows[0])
    head = "".join(f'<th style="{_CELL}">{html.escape(c)}</th>' for c in cols)
    body = "".join("<tr>" + "".join(f'<td style="{_CELL}">{html.escape(str(r[c]))}</td>' for c in cols) + "</tr>"
                   for r in rows)
    return f'<table style="{_TABLE}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _str(v) -> str:
    return "-" if v is None or (isinstance(v, float) and v != v) else str(v)


def _int(v) -> int:
    try:
        return 0 if v is None or v != v else int(v)
    except (TypeError, ValueError):
        return 0


# -- a session ---------------------------------------------------------------------------------------------
class SessionView:
    """One session of a :class:`~vtdata.dataset.Dataset` (``ds.session(id)``): HTML in Jupyter, a text
    summary elsewhere, and shortcuts to its frames, images, streams and figure."""

    def __init__(self, ds, session_id: str):
        ds._session_row(session_id)  # KeyError naming the id when unknown
        self.ds = ds
        self.session_id = session_id

    @property
    def row(self):
        return self.ds.sessions.loc[self.session_id]

    def frames(self, columns=None, pandas: bool = True):
        return self.ds.frames(columns, filter={"session": [self.session_id]}, pandas=pandas)

    def image(self, index: int) -> np.ndarray:
        return self.ds.image(self.session_id, index)

    def stream(self, name: str = "tactile"):
        return self.ds.stream(self.session_id, name)

    def plot(self, frames=6, ax=None):
        from vtdata.plot import session

        return session(self.ds, self.session_id, frames=frames, ax=ax)

    def _repr_html_(self) -> str:
        return session_html(self.ds, self.session_id)

    def __repr__(self) -> str:
        r = self.row
        flags = [name for name in ("truncated", "repaired") if bool(r.get(name))]
        dropped = _int(r.get("frames_dropped_decode")) + _int(r.get("frames_dropped_sync"))
        return (f"Session {self.session_id}: task {_str(r.get('task'))}, split {_str(r.get('split'))}, "
                f"{_int(r.get('n_frames'))} frames, {format_duration(float(r.get('duration_s') or 0.0))}, "
                f"{_int(r.get('n_tactile'))} tactile samples, flags {','.join(flags) or '-'}, "
                f"{dropped} dropped frames, {_int(r.get('messages_dropped'))} dropped messages "
                f"({_str(r.get('source_path'))})")
