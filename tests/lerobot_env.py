"""The virtual environment in which LeRobot's own reader checks our exports.

LeRobot pins an older torch than vtdex, so it cannot live in vtdex's environment. This one is made once
and cached (``$VTDEX_LEROBOT_VENV``, default ``~/.cache/vtdex/lerobot-<version>-<key of the recipe>``, one for
every checkout: the ``.pth`` is pointed at the running checkout's environment on each use): ``lerobot``
without its dependencies, the packages its dataset reader imports (datasets, huggingface-hub, accelerate,
torchcodec and PyAV for video), and vtdex's own environment on the path after them for torch, torchvision,
numpy, pyarrow and pandas (a ``.pth`` file), so that nothing of several GB is downloaded. Made under a
temporary name and renamed into place: a run killed while installing leaves nothing half made.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

LEROBOT = "lerobot==0.4.4"
PACKAGES = ["datasets>=4,<5", "huggingface-hub>=0.34.2,<0.36", "accelerate>=1.10,<2", "av>=15,<16", "torchcodec==1.0.0"]


def lerobot_python() -> tuple[Path | None, str]:
    """The environment's Python, made if missing; ``(None, why)`` when it cannot be made (no network,
    no such package): the caller skips with that reason."""
    site = sysconfig.get_paths()["purelib"]
    key = hashlib.sha256("\n".join([LEROBOT, *PACKAGES, sys.version]).encode()).hexdigest()[:12]
    root = Path(os.environ.get("VTDEX_LEROBOT_VENV") or Path.home() / ".cache" / "vtdex" / f"lerobot-0.4.4-{key}")
    python = root / "bin" / "python"
    if python.exists():  # one environment for every checkout: its .pth names this checkout's packages
        pth = next(root.glob("lib/python*/site-packages/zz_vtdex_env.pth"), None)
        if pth is not None and pth.read_text().strip() != site:
            pth.write_text(site + "\n")
        return python, ""
    for old in root.parent.glob("lerobot-*"):  # environments of earlier keys (another recipe or checkout)
        if old != root and not old.name.startswith("."):
            shutil.rmtree(old, ignore_errors=True)
    tmp = root.with_name(f".{root.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(tmp)], check=True, capture_output=True)
        own = Path(sysconfig.get_paths(vars={"base": str(tmp), "platbase": str(tmp)})["purelib"])
        own.mkdir(parents=True, exist_ok=True)
        (own / "zz_vtdex_env.pth").write_text(site + "\n")  # after the environment's own packages
        pip = [str(tmp / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
        for args in ([*pip, "--no-deps", LEROBOT], [*pip, *PACKAGES]):
            r = subprocess.run(args, capture_output=True, text=True, timeout=900)
            if r.returncode:
                shutil.rmtree(tmp, ignore_errors=True)
                return None, f"pip could not install {' '.join(args[7:])}: {r.stderr.strip().splitlines()[-1:]}"
        # the venv's python resolves through the moved folder's own bin after the rename
        os.replace(tmp, root)
    except (OSError, subprocess.SubprocessError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        return None, f"could not make the LeRobot environment at {root}: {exc}"
    return python, ""
