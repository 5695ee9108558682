"""The README's loader snippet in a plain script: under ``if __name__ == "__main__":`` it works with workers;
iterated at the script's top level (the workers import the script first and would start the loop again)
it fails with one line saying what to add, not multiprocessing's ~150 lines of bootstrapping errors."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.synth import SynthConfig, synth_session


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("script_store")
    for k in range(2):
        synth_session(root / "src" / f"s{k}", "mcap", seed=80 + k, task="lever", cfg=SynthConfig(seconds=1, width=64, height=48))
    ingest([root / "src"], root / "store", IngestOptions(image_size=32, val_fraction=0.0), progress=False)
    return root / "store"


def run_script(tmp_path, body: str) -> subprocess.CompletedProcess:
    script = tmp_path / "script.py"
    script.write_text(textwrap.dedent(body), encoding="utf-8")
    env = dict(os.environ, MUJOCO_GL="egl")
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=300)


SNIPPET = """
    import vtdata
    def flip(img, rng):
        return img[:, ::-1].copy()
    {guard}
        ds = vtdata.open({store!r})
        loader = ds.torch("train", fields=("image", "tactile"), batch_size=8, num_workers=2, seed=0, augment=flip)
        n = 0
        for batch in loader:
            n += len(batch["image"])
        print("frames", n, tuple(batch["image"].shape[1:]))
    """


def test_the_readme_loader_snippet_works_in_a_script_under_the_main_guard(store, tmp_path):
    r = run_script(tmp_path, SNIPPET.format(guard='if __name__ == "__main__":', store=str(store)))
    assert r.returncode == 0, r.stderr[-3000:]
    words = r.stdout.split()
    assert words[0] == "frames" and int(words[1]) > 0 and int(words[1]) % 8 == 0 and words[2:] == ["(3,", "32,", "32)"]
    assert "Traceback" not in r.stderr


def test_a_loop_at_a_scripts_top_level_says_in_one_line_what_to_add(store, tmp_path):
    r = run_script(tmp_path, SNIPPET.format(guard="if True:", store=str(store)))
    assert r.returncode != 0 and "frames" not in r.stdout
    errors = [line for line in r.stderr.splitlines() if 'if __name__ == "__main__":' in line]
    assert len(errors) == 1 and errors[0].startswith("RuntimeError: loader workers exited at start"), r.stderr
    assert "bootstrapping" not in r.stderr and len(r.stderr.splitlines()) < 12, r.stderr
