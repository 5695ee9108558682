"""Figures of a dataset: a session at a glance (thumbnails, hand diagrams, tactile raster) and the
reusable hand diagram of the 20 pads in their glove-grid layout.

``session`` draws through pyplot (so it shows in Jupyter like any figure); the helpers draw on any
axes and never touch global state. Set ``MPLBACKEND=Agg`` (or ``matplotlib.use("Agg")``) without a
display.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vtdata.layout import Layout, load_layout

CONTACT_COLOR = "#d62728"
ONSET_COLOR = "#ff7f0e"
MARK_COLOR = "#1f77b4"


# -- data ------------------------------------------------------------------------------------------------
def session_tactile(ds, session_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps_ns[n], tactile[n, sensors] uint8) of one session's frames, in frame order."""
    ds._session_row(session_id)  # a clear KeyError for an unknown id
    t = ds.frames(columns=["frame_index", "timestamp_ns", "tactile"], filter={"session": [session_id]})
    t = t.sort_by("frame_index")
    n = len(ds.layout)
    tactile = np.asarray(t["tactile"].combine_chunks().flatten(), np.uint8).reshape(-1, n)
    return t["timestamp_ns"].to_numpy(), tactile


def onsets(tactile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frame, sensor) of every contact onset: a sensor going 0 -> 1 from one frame to the next."""
    rising = np.diff(np.asarray(tactile, np.int8), axis=0) > 0
    frame, sensor = np.nonzero(rising)
    return frame + 1, sensor


def pick_frames(n_frames: int, frames: int | Sequence[int]) -> list[int]:
    """Evenly spaced frame indices (first and last included), or the given ones checked against n."""
    if isinstance(frames, (int, np.integer)):
        k = max(1, min(int(frames), n_frames))
        return sorted({int(round(v)) for v in np.linspace(0, n_frames - 1, k)})
    picked = [int(i) for i in frames]
    bad = [i for i in picked if not 0 <= i < n_frames]
    if bad:
        raise IndexError(f"frames {bad} out of range: the session has {n_frames} frames")
    return picked


# -- drawing helpers ---------------------------------------------------------------------------------------
def hand_diagram(ax, contacts, layout: Layout | None = None, *, cmap=None, vmin: float = 0.0, vmax: float = 1.0,
                 on_color: str = CONTACT_COLOR, off_color: str = "white", labels: bool = False,
                 title: str | None = None) -> dict:
    """Draw the pads of ``layout`` on ``ax`` at their glove-grid cells and return ``{sensor name: patch}``.

    Rows are distal (top), middle, proximal, knuckle; columns little..thumb; the palm sits at its own
    cell ([3][4] for glove20) drawn larger. ``contacts`` holds one value per sensor in layout order:
    without ``cmap`` a pad is filled with ``on_color`` where its value is non-zero (binary contact);
    with ``cmap`` (a name or a Colormap) every pad is coloured by its value in ``[vmin, vmax]`` (for
    attention weights or reconstruction errors). Each patch carries the sensor name as its ``gid``.
    """
    import matplotlib as mpl
    from matplotlib.patches import Circle, FancyBboxPatch

    layout = layout or load_layout()
    values = np.asarray(contacts, dtype=float).reshape(-1)
    if values.size != len(layout):
        raise ValueError(f"hand_diagram: expected {len(layout)} values (layout {layout.id}), got {values.size}")
    colormap = mpl.colormaps[cmap] if isinstance(cmap, str) else cmap
    rows, cols = layout.grid_shape
    # Finger outlines behind the pads: one rounded bar per column over the cells that hold a finger pad,
    # and the palm block over the knuckle row.
    for c in range(cols):
        finger_rows = [s.grid[0] for s in layout.sensors if s.grid[1] == c and s.segment != "palm"
                       and s.segment != "knuckle"]
        if finger_rows:
            top, bottom = min(finger_rows), max(finger_rows)
            ax.add_patch(FancyBboxPatch((c - 0.36, -bottom - 0.42), 0.72, bottom - top + 0.84,
                                        boxstyle="round,pad=0,rounding_size=0.3", facecolor="#f1e4d8",
                                        edgecolor="#b89f8a", lw=0.8, zorder=0))
    knuckle_row = max(s.grid[0] for s in layout.sensors)
    ax.add_patch(FancyBboxPatch((-0.48, -knuckle_row - 0.5), cols - 0.04, 1.0,
                                boxstyle="round,pad=0,rounding_size=0.25", facecolor="#f1e4d8",
                                edgecolor="#b89f8a", lw=0.8, zorder=0))
    patches = {}
    for s, v in zip(layout.sensors, values):
        if colormap is not None:
            face = colormap(float(np.clip((v - vmin) / max(vmax - vmin, 1e-12), 0, 1)))
        else:
            face = on_color if v != 0 else off_color
        r, c = s.grid
        radius = 0.36 if s.segment == "palm" else 0.27
        p = Circle((c, -r), radius, facecolor=face, edgecolor="#444444", lw=0.8, zorder=2, gid=s.name)
        ax.add_patch(p)
        patches[s.name] = p
        if labels:
            ax.text(c, -r, s.segment[:1].upper() if s.segment != "palm" else "P", ha="center", va="center",
                    fontsize=6, zorder=3, color="#222222")
    ax.set_xlim(-0.6, cols - 0.4)
    ax.set_ylim(-rows + 0.4, 0.6)
    ax.set_aspect("equal")
    ax.set_xticks(range(cols))
    ax.set_xticklabels(list(layout.cols), fontsize=6)
    ax.tick_params(length=0, pad=1)
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    if title:
        ax.set_title(title, fontsize=7)
    return patches


def tactile_raster(ax, tactile: np.ndarray, layout: Layout | None = None, *, timestamps_ns: np.ndarray | None = None,
                   marks: Sequence[int] = (), show_onsets: bool = True, fontsize: float = 7):
    """Sensors x frames raster of binary contact on ``ax`` (frame index on x, sensor names on y).

    Returns the ``AxesImage``; its array is ``tactile.T``. Onsets (0 -> 1) are marked with triangles
    (a scatter with gid ``"onsets"``), ``marks`` with vertical lines; with ``timestamps_ns`` a secondary
    axis on top reads seconds from the first frame.
    """
    from matplotlib.colors import ListedColormap

    layout = layout or load_layout()
    tac = np.asarray(tactile, np.uint8)
    n, k = tac.shape
    im = ax.imshow(tac.T, aspect="auto", interpolation="nearest", cmap=ListedColormap(["#f7f7f7", "#303030"]),
                   vmin=0, vmax=1, extent=(-0.5, n - 0.5, k - 0.5, -0.5))
    im.set_gid("raster")
    ax.set_yticks(range(k))
    ax.set_yticklabels(layout.names, fontsize=fontsize)
    ax.set_xlabel("frame", fontsize=fontsize + 1)
    ax.tick_params(axis="x", labelsize=fontsize)
    # Thin separators between the finger groups (and before the knuckles and palm).
    segs = [s.finger if s.segment not in ("knuckle", "palm") else s.segment for s in layout.sensors]
    for i in range(1, k):
        if segs[i] != segs[i - 1]:
            ax.axhline(i - 0.5, color="#9e9e9e", lw=0.5)
    if show_onsets:
        f, s = onsets(tac)
        ax.scatter(f - 0.5, s, marker=">", s=24, color=ONSET_COLOR, edgecolors="none", zorder=3, gid="onsets",
                   label=f"contact onset ({len(f)})")
    for i, m in enumerate(marks):
        ax.axvline(m, color=MARK_COLOR, lw=1.0, ls="--", zorder=4, label="thumbnail frames" if i == 0 else None)
    if timestamps_ns is not None and n > 1:
        t = (np.asarray(timestamps_ns, np.int64) - int(timestamps_ns[0])) / 1e9
        idx = np.arange(n, dtype=float)
        sec = ax.secondary_xaxis("top", functions=(lambda x: np.interp(x, idx, t), lambda s_: np.interp(s_, t, idx)))
        sec.set_xlabel("time (s)", fontsize=fontsize + 1)
        sec.tick_params(labelsize=fontsize)
    ax.set_xlim(-0.5, n - 0.5)
    return im


# -- the session figure ----------------------------------------------------------------------------------
def session(ds, session_id: str, frames: int | Sequence[int] = 6, ax=None):
    """One session at a glance; returns the matplotlib ``Figure``.

    Top: ``frames`` evenly spaced thumbnails (or the given frame indices), each with the hand diagram
    of that frame's contacts under it. Bottom: the tactile raster (sensors x frames) with contact onsets
    marked and dashed lines at the thumbnail frames. With ``ax``, the figure is drawn in that axes'
    place (its subplot slot is subdivided) instead of a new figure.
    """
    row = ds._session_row(session_id)
    layout = ds.layout
    ts, tac = session_tactile(ds, session_id)
    if len(tac) == 0:
        raise ValueError(f"session {session_id} has no frames to plot")
    picked = pick_frames(len(tac), frames)
    k = len(picked)
    if ax is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(max(8.0, 1.55 * k + 1.5), 8.4), layout="constrained")
        spec = fig.add_gridspec(3, k, height_ratios=[1.0, 0.9, 2.6])
    else:
        fig = ax.figure
        slot = ax.get_subplotspec()
        if slot is None:
            raise ValueError("plot.session: ax must be a subplot (made by add_subplot or subplots)")
        ax.remove()
        spec = slot.subgridspec(3, k, height_ratios=[1.0, 0.9, 2.6])
    t0 = int(ts[0])
    for j, i in enumerate(picked):
        a = fig.add_subplot(spec[0, j])
        a.imshow(ds.image(session_id, i))
        a.set_title(f"frame {i}\n{(int(ts[i]) - t0) / 1e9:.2f} s", fontsize=8)
        a.set_xticks([])
        a.set_yticks([])
        a.set_gid(f"thumbnail-{i}")
        h = fig.add_subplot(spec[1, j])
        hand_diagram(h, tac[i], layout, title=f"{int(tac[i].sum())} pads in contact")
        h.set_gid(f"hand-{i}")
    r = fig.add_subplot(spec[2, :])
    r.set_gid("raster")
    tactile_raster(r, tac, layout, timestamps_ns=ts, marks=picked)
    r.legend(loc="upper right", fontsize=7, framealpha=0.9)
    fig.suptitle(_title(row, len(tac)), fontsize=11)
    return fig


def _title(row, n_frames: int) -> str:
    task = row.get("task") or "no task"
    try:
        from vtdata.tasks import task_info

        task = f"{task} ({task_info(task).title})"
    except KeyError:
        pass
    duration = float(row["duration_s"]) if row.get("duration_s") is not None else 0.0
    return f"session {row['session_id']}: {task}, {duration:.2f} s, {n_frames} frames"
