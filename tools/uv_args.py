"""Prints the ``uv pip install`` arguments that make uv install what pip would on this machine.

Why by hand: uv reads its own settings, not pip's. The Makefile installs the environment with uv (about
4x faster than pip for torch and its CUDA libraries: parallel unpacking, hard links from its cache) and
must take the same builds pip takes, so pip's find-links, index URLs and constraints (``pip config list``:
files and PIP_* variables) are passed on. ``unsafe-best-match`` is pip's rule: the best version over
every index, not the first index that has the package.

    uv pip install $(python tools/uv_args.py) -e '.[dev]'
"""

from __future__ import annotations

import shlex
import subprocess
import sys

FLAGS = {"find-links": "--find-links", "extra-index-url": "--extra-index-url", "index-url": "--index-url",
         "constraint": "--constraint"}


def pip_settings() -> dict[str, str]:
    r = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True)
    out: dict[str, str] = {}
    for line in r.stdout.splitlines():  # e.g. global.find-links='/opt/wheels' or :env:.find-links='...'
        key, _, value = line.partition("=")
        name = key.rsplit(".", 1)[-1]
        if name in FLAGS:
            out[name] = value.strip().strip("'\"")  # a later (more specific) source wins, as in pip
    return out


def main() -> None:
    args = ["--index-strategy", "unsafe-best-match"]
    for name, value in pip_settings().items():
        for item in value.split():
            args += [FLAGS[name], item]
    print(shlex.join(args))


if __name__ == "__main__":
    main()
