"""The two pictures of docs/interop.md: what ``vtdata export`` hands to LeRobot and to Foxglove.

    python examples/interop_figures.py OUT_DIR

Builds a small store the way a user would, through the CLI (``vtdata synth``: 2 sessions of 3 s of the
bottle_cap task, then ``vtdata ingest --image-size 96``), exports it with ``vtdata export --format lerobot``
and ``--format mcap`` into a temporary folder, and reads the exports back with the other side's tools only:

- ``OUT_DIR/export_lerobot.png``: the LeRobot dataset read with pyarrow (``meta/info.json`` and
  ``data/chunk-000/file-000.parquet``, the columns ``LeRobotDataset`` serves): four frames of episode 0
  (``observation.image``), their ``observation.tactile_window`` (K raw 200 Hz samples x 20 sensors) and
  a few joints of ``observation.state`` over ``timestamp``;
- ``OUT_DIR/export_mcap.png``: one exported MCAP read with the ``mcap`` package's reader: the messages per
  topic at their log times (as ``mcap info`` or Foxglove list them) and one camera frame decoded from its
  ``sensor_msgs/msg/CompressedImage`` (``mcap_ros2``'s decoder).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from matplotlib.colors import PowerNorm  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from vtdata.images import decode_rgb  # noqa: E402

CAMERA = "/camera/color/image_raw/compressed"


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def vtdata(*args: str) -> None:
    exe = Path(sys.executable).with_name("vtdata")
    subprocess.run([str(exe) if exe.exists() else shutil.which("vtdata") or "vtdata", *args], check=True,
                   stdout=subprocess.DEVNULL)


def build(tmp: Path) -> None:
    vtdata("synth", "--sessions", "2", "--seconds", "3", "--size", "320x240", "--seed", "1", "--task", "bottle_cap",
           "--out", str(tmp / "rec"))
    vtdata("ingest", str(tmp / "rec"), "--out", str(tmp / "store"), "--image-size", "96", "--no-progress")
    vtdata("export", str(tmp / "store"), "--format", "lerobot", "--out", str(tmp / "lerobot"))
    vtdata("export", str(tmp / "store"), "--format", "mcap", "--out", str(tmp / "mcap"))


def lerobot_figure(root: Path, out: Path) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    table = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pandas()
    ep = table[table.episode_index == 0].reset_index(drop=True)
    raw = np.stack(ep["observation.tactile_raw"].map(np.stack))
    touched = np.flatnonzero(raw.max(1) > 2 * raw[0].max())  # the first contact: show the window filling up
    start = max(0, int(touched[0]) - 2) if len(touched) else 0
    picks = np.linspace(start, len(ep) - 1, 4).round().astype(int)
    k, sensors = info["features"]["observation.tactile_window"]["shape"]
    windows = [np.stack(ep["observation.tactile_window"][i]) for i in picks]
    vmax = max(float(np.nanmax(w)) for w in windows)
    fig = plt.figure(figsize=(9, 5.6))
    grid = fig.add_gridspec(3, 4, height_ratios=[1.25, 0.8, 1.0], hspace=0.5, wspace=0.12,
                            left=0.08, right=0.9, top=0.83, bottom=0.08)
    cmap = plt.get_cmap("magma").with_extremes(bad="0.85")
    for col, (i, win) in enumerate(zip(picks, windows)):
        row = ep.iloc[i]
        top = ax = fig.add_subplot(grid[0, col])
        ax.imshow(decode_rgb(row["observation.image"]["bytes"]))
        ax.set_title(f"frame_index {row.frame_index}\ntimestamp {row.timestamp:.3f} s", fontsize=8.5)
        ax.set_xticks([]), ax.set_yticks([])
        ax = fig.add_subplot(grid[1, col])
        im = ax.imshow(win, cmap=cmap, norm=PowerNorm(0.5, 0, vmax), aspect="auto", interpolation="nearest")
        dt = np.asarray(row["observation.tactile_window_dt"], float) * 1000
        ax.set_title(f"{np.nanmax(dt):.0f} to {np.nanmin(dt):.0f} ms before", fontsize=7.5, pad=3)
        ax.set_yticks([0, k - 1], ["oldest", "newest"] if col == 0 else [], fontsize=7)
        ax.set_xticks([0, sensors - 1], ["0", str(sensors - 1)], fontsize=7)
        ax.set_xlabel("sensor", fontsize=7.5, labelpad=-6)
        if col == 0:
            ax.set_ylabel(f"K={k}", fontsize=7.5)
    cax = fig.add_axes([0.915, 0.375, 0.012, 0.17])
    fig.colorbar(im, cax=cax).ax.tick_params(labelsize=7)
    cax.set_title("raw", fontsize=7)
    y = (top.get_position().y0 + ax.get_position().y1 + 0.035) / 2  # between the pictures and the windows' titles
    fig.text(0.08, y, "observation.tactile_window: the K most recent raw 200 Hz samples at or before each "
             "frame (rows; grey: NaN padding)", fontsize=8, va="center")
    ax = fig.add_subplot(grid[2, :])
    state = np.stack(ep["observation.state"].map(np.asarray))
    for j in np.sort(np.argsort(state.std(0))[-4:]):
        ax.plot(ep.timestamp, state[:, j], lw=1.2, label=f"[{j}]")
    for i in picks:
        ax.axvline(ep.timestamp[i], color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("timestamp (s) = frame_index / fps   (dotted: the four frames above)", fontsize=8)
    ax.set_ylabel("observation.state", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, ncol=4, loc="upper left", frameon=False, title=f"4 of {state.shape[1]} joints",
              title_fontsize=7, alignment="left")
    ax.set_xlim(0, ep.timestamp.iloc[-1])
    fig.suptitle(f"vtdata export --format lerobot: what LeRobotDataset serves (LeRobot {info['codebase_version']}, "
                 f"{info['fps']} fps)\nepisode 0 of {info['total_episodes']}, {len(ep)} frames; features "
                 "observation.image, observation.tactile_window, observation.state", fontsize=9.5)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def mcap_figure(path: Path, out: Path) -> None:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        times: dict[int, list[int]] = {cid: [] for cid in summary.channels}
        for _, channel, message in reader.iter_messages():
            times[channel.id].append(message.log_time)
        frames = [(m.log_time, ros) for _, _, m, ros in reader.iter_decoded_messages(topics=[CAMERA])]
    t0 = summary.statistics.message_start_time
    log_ns, ros = frames[len(frames) // 2]
    fig = plt.figure(figsize=(9, 4.6))
    ax = fig.add_axes([0.03, 0.12, 0.62, 0.72])
    channels = sorted(summary.channels.values(), key=lambda c: c.topic)
    for row, ch in enumerate(channels):
        t = (np.asarray(times[ch.id]) - t0) / 1e9
        y = len(channels) - 1 - row
        ax.vlines(t, y - 0.32, y + 0.02, lw=0.6 if len(t) > 200 else 0.9, color=f"C{row}")
        ax.text(0.0, y + 0.1, f"{ch.topic}   {summary.schemas[ch.schema_id].name}   {plural(len(t), 'message')}",
                fontsize=7.5, va="bottom")
    ax.axvline((log_ns - t0) / 1e9, color="k", lw=0.8, ls="--")
    ax.set_ylim(-0.5, len(channels) - 0.2)
    ax.set_yticks([])
    ax.set_xlim(-0.02, (summary.statistics.message_end_time - t0) / 1e9 + 0.02)
    ax.set_xlabel("log time (s from the first message)", fontsize=8)
    ax.tick_params(labelsize=7)
    st = summary.statistics
    ax.set_title(f"messages per topic: {plural(st.message_count, 'message')} on {plural(len(channels), 'topic')}, "
                 f"{plural(st.chunk_count, 'chunk')}", fontsize=8.5)
    ax = fig.add_axes([0.69, 0.2, 0.29, 0.56])
    ax.imshow(decode_rgb(bytes(ros.data)))
    ax.set_xticks([]), ax.set_yticks([])
    ax.set_title(f"{CAMERA}\nsensor_msgs/msg/CompressedImage ({ros.format})\nlog time "
                 f"{(log_ns - t0) / 1e9:.3f} s (dashed line)", fontsize=7.5)
    fig.suptitle(f"vtdata export --format mcap: {path.name}, read with mcap.reader.make_reader (ros2 profile, "
                 "CDR messages)", fontsize=9.5)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(__doc__.split("\n\n")[1])
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build(tmp)
        lerobot_figure(tmp / "lerobot", out / "export_lerobot.png")
        first = json.loads((tmp / "lerobot/meta/info.json").read_text())["vtdex"]["sessions"][0]  # episode 0's
        mcap_figure(tmp / "mcap" / f"{first}.mcap", out / "export_mcap.png")
    for name in ("export_lerobot.png", "export_mcap.png"):
        print(f"{out / name}: {(out / name).stat().st_size // 1024} kB")


if __name__ == "__main__":
    main()
