"""Reliability class 9: tampered vtmae checkpoints. A copy of a real tiny run with its ``config.json``
(runaway depth, other shapes, not JSON), ``model.safetensors`` (NaN weights, an extra tensor, garbage),
``latest.json`` (pointing outside the run, not an object) or ``state.json`` (lr 1e9, NaN) changed, through
``vtmae encode`` and ``vtmae train --resume``: refused in one line naming the file, nothing written.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.reliability_checks import digest
from benchmarks.reliability_harness import Result, Verdict, case, vtmae
from benchmarks.reliability_inputs import TRAIN, mae_run


# 9. tampered vtmae checkpoints ---------------------------------------------------------------------------------------
def _ckpt(run_dir: Path) -> Path:
    return run_dir / json.loads((run_dir / "latest.json").read_text())["checkpoint"]


def _edit_json(path: Path, edit: Callable[[object], object]) -> None:
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def _safetensors(path: Path, edit: Callable[[dict], dict]) -> None:
    from safetensors.numpy import load_file, save_file

    save_file(edit(dict(load_file(str(path)))), str(path))


def _nan_token(sd: dict) -> dict:
    sd["ipl_token"] = np.full_like(sd["ipl_token"], np.nan)
    return sd


def _extra_tensor(sd: dict) -> dict:
    sd["surprise"] = np.zeros(3, np.float32)
    return sd


def _set_lr(value: float):
    def edit(doc):
        doc["optimizer"]["param_groups"][0]["lr"] = value
        return doc
    return edit


def _outside(rel: bool):
    def tamper(run_dir: Path) -> None:
        elsewhere = run_dir.parent / "elsewhere"
        shutil.copytree(_ckpt(run_dir), elsewhere)
        (run_dir / "latest.json").write_text(json.dumps({"checkpoint": "../elsewhere" if rel else str(elsewhere)}))
    return tamper


def _ckpt_case(d: Path, tamper: Callable[[Path], None], command: str, must: str) -> Result:
    source, store = mae_run()
    run_dir = d / "run"
    shutil.copytree(source, run_dir)
    tamper(run_dir)
    before = digest(run_dir)
    out = d / "h.parquet"
    if command == "encode":
        res = vtmae("encode", "--checkpoint", run_dir, "--data", store, "--out", out, "--no-progress")
    else:
        res = vtmae("train", "--data", store, "--out", run_dir, "--resume", *TRAIN[:1], "4", *TRAIN[2:])
    v = Verdict()
    lines = res.lines()
    if res.rc == 0:
        v.silent.append(f"vtmae {command} accepted the tampered checkpoint")
    else:
        if len(lines) != 1:
            v.problems.append(f"{len(lines)} stderr lines, expected 1")
        if not lines or must not in lines[0]:
            v.problems.append(f"the line does not name {must}")
        if out.exists():
            v.problems.append("an output file was written")
        if digest(run_dir) != before:
            v.problems.append("the run folder was changed")
        v.notes.append(f"{res.seconds:.1f} s")
    return Result([res], v, 2)


def _cfg(**changes):
    return lambda r: _edit_json(_ckpt(r) / "config.json", lambda doc: {**doc, **changes})


case(9, "config.json depth 100000 (encode)")(lambda d: _ckpt_case(d, _cfg(depth=100_000), "encode", "config.json"))
case(9, "config.json embed_dim 64: shapes mismatch (encode)")(
    lambda d: _ckpt_case(d, _cfg(embed_dim=64), "encode", "model.safetensors"))
case(9, "NaN weights (encode)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _nan_token), "encode", "model.safetensors"))
case(9, "an extra tensor (encode)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _extra_tensor), "encode", "model.safetensors"))
case(9, "model.safetensors garbage (encode)")(
    lambda d: _ckpt_case(d, lambda r: (_ckpt(r) / "model.safetensors").write_bytes(b"\xff" * 64), "encode", "model.safetensors"))
case(9, "config.json not JSON (encode)")(
    lambda d: _ckpt_case(d, lambda r: (_ckpt(r) / "config.json").write_text("{not json"), "encode", "config.json"))
case(9, "latest.json ../elsewhere (encode)")(lambda d: _ckpt_case(d, _outside(True), "encode", "latest.json"))
case(9, "latest.json absolute path outside (encode)")(lambda d: _ckpt_case(d, _outside(False), "encode", "latest.json"))
case(9, "latest.json [1] (encode)")(lambda d: _ckpt_case(d, lambda r: (r / "latest.json").write_text("[1]"), "encode", "latest.json"))
case(9, "state.json lr 1e9 (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _edit_json(_ckpt(r) / "state.json", _set_lr(1e9)), "train", "state.json"))
case(9, "state.json lr NaN (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _edit_json(_ckpt(r) / "state.json", _set_lr(float("nan"))), "train", "state.json"))
case(9, "config.json depth 100000 (train --resume)")(lambda d: _ckpt_case(d, _cfg(depth=100_000), "train", "config.json"))
case(9, "config.json embed_dim 64: shapes mismatch (train --resume)")(
    lambda d: _ckpt_case(d, _cfg(embed_dim=64), "train", "model.safetensors"))
case(9, "NaN weights (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _nan_token), "train", "model.safetensors"))
case(9, "latest.json ../elsewhere (train --resume)")(lambda d: _ckpt_case(d, _outside(True), "train", "latest.json"))
