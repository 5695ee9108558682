"""Run by tests/test_export_lerobot.py inside the LeRobot virtual environment (tests/lerobot_env.py):
read datasets with LeRobot's own ``LeRobotDataset`` (offline) and save every item's tensors to an npz.

    python tests/lerobot_read.py DATASET_DIR OUT.npz [DATASET_DIR OUT.npz ...]

Prints one JSON line per dataset; ``{"skip": why}`` for a video dataset when torchcodec cannot load
(FFmpeg's shared libraries missing: .ci/run installs them).
"""

import json
import sys

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

for root, out in zip(sys.argv[1::2], sys.argv[2::2]):
    ds = LeRobotDataset("vtdex/export", root=root)
    if ds.meta.video_keys:
        try:
            import torchcodec.decoders  # noqa: F401
        except Exception as exc:  # noqa: BLE001 (torchcodec raises RuntimeError or OSError naming the library)
            print(json.dumps({"skip": f"torchcodec cannot load ({type(exc).__name__}); install FFmpeg's shared "
                              "libraries (Debian: libavcodec59 libavformat59 libavutil57 libswscale6 ...)"}))
            continue
    items = [ds[i] for i in range(len(ds))]
    arrays = {}
    for key in items[0]:
        if key == "task":
            continue
        value = np.stack([np.asarray(item[key]) for item in items])
        arrays[key.replace(".", "__")] = np.round(value * 255).astype(np.uint8) if key in ds.meta.camera_keys else value
    arrays["task"] = np.array([item["task"] for item in items])
    np.savez(out, **arrays)
    print(json.dumps({"frames": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "camera_keys": ds.meta.camera_keys,
                      "video_backend": ds.video_backend, "stats_keys": sorted(ds.meta.stats)}))
