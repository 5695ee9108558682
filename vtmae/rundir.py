"""A vtmae run folder: what marks one, what ``--overwrite`` removes, and its ``metrics.csv`` + TensorBoard.

A folder that holds a run (``RUN_MARKERS``) takes a new run only with ``--resume`` (continue it) or
``--overwrite`` (replace it: the run's own files, ``RUN_FILES``, go and other files stay; a folder without
``train_config.json`` is never replaced). vtpolicy's runs (``vtpolicy.runs``) follow the same idea for
folders that hold only their run; vtmae does not import vtpolicy, and its folders may hold the user's
notes beside the run, hence this module.
"""

from __future__ import annotations

import contextlib
import csv
import shutil
from pathlib import Path

from vtmae import checkpoint as ckpt_io

CONFIG = "train_config.json"
RUN_MARKERS = (CONFIG, "checkpoints", ckpt_io.LATEST, "metrics.csv")
"""What makes a folder hold a run: a new run there is refused without --resume or --overwrite."""
RUN_FILES = (*RUN_MARKERS, "summary.json", "tb", "rank*.json", f".{ckpt_io.LATEST}.tmp-*", ckpt_io.LATEST + ".tmp")
"""What --overwrite removes from a vtmae run's folder (anything else in it is kept); ``.latest.json.tmp-PID`` is
the temporary name of ``latest.json`` (``latest.json.tmp`` an earlier vtdex's)."""


class SetupError(ValueError):
    """A run that cannot start (the message is one line for the command line); nothing has been written."""


class CannotResume(SetupError):
    """A checkpoint this run cannot continue exactly (the message is one line for the command line)."""


class RunExists(SetupError):
    """``--out`` already holds a run, and neither --resume nor --overwrite was given."""


CSV_FIELDS = ("split", "step", "epoch", "loss", "loss_image", "loss_tactile", "lr", "samples_per_s",
              "tactile_acc", "majority_acc", "per_sensor_majority_acc", "train_prior_majority_acc",
              "tactile_auroc", "tactile_auroc_ci", "wall_s")


def run_dir_problem(out: Path, resume: bool, overwrite: bool) -> SetupError | None:
    """Why a run cannot start in ``out`` (None: it can). A folder that holds a run (``RUN_MARKERS``) takes a
    new one only with ``resume`` (continue it) or ``overwrite`` (replace it), and ``overwrite`` only replaces
    a vtmae run (a folder with ``train_config.json``)."""
    if resume and overwrite:
        return SetupError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if out.exists() and not out.is_dir():
        return SetupError(f"--out {out}: a file, not a folder")
    found = [n for n in RUN_MARKERS if (out / n).exists()]
    if not found or resume:
        return None
    if not overwrite:
        return RunExists(f"--out {out} already holds a run ({', '.join(found)}): continue it with --resume, "
                         "replace it with --overwrite, or choose another --out")
    if not (out / CONFIG).is_file():
        return SetupError(f"--out {out} holds {', '.join(found)} but no {CONFIG}, so it is not a vtmae run: "
                          "--overwrite only replaces a vtmae run; move it away or choose another --out")
    return None


def never_checkpointed(resume: str | Path | None, out: Path) -> bool:
    """Whether ``--resume`` names the run in ``out`` and that run was stopped before its first checkpoint
    (its config written, no ``latest.json``): there is nothing to continue, so it starts again."""
    if not resume or not (out / CONFIG).is_file() or (out / ckpt_io.LATEST).exists():
        return False
    if Path(resume).resolve() != out.resolve():
        return False
    return not any((p / "model.safetensors").is_file() for p in (out / "checkpoints").glob("step_*"))


def clear_run(out: Path) -> None:
    """Remove a vtmae run's own files from ``out`` (``RUN_FILES``); other files stay."""
    for pattern in RUN_FILES:
        for p in out.glob(pattern):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()


class Metrics:
    """Rows to ``metrics.csv`` (always) and TensorBoard (when ``torch.utils.tensorboard`` imports)."""

    def __init__(self, run: Path, keep_until_step: int | None, enabled: bool):
        self.enabled = enabled
        self.path = run / "metrics.csv"
        self.tb = None
        if not enabled:
            return
        rows = []
        if keep_until_step is not None and self.path.exists():  # resume: drop what came after the checkpoint
            with open(self.path, newline="", encoding="utf-8") as fh:
                for r in csv.DictReader(fh):
                    with contextlib.suppress(TypeError, ValueError):
                        if int(r["step"]) <= keep_until_step and None not in r.values():
                            rows.append(r)
        self.fh = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (open for the run)
        self.writer = csv.DictWriter(self.fh, CSV_FIELDS)
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.fh.flush()
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"), purge_step=keep_until_step)
        except ImportError:
            self.tb = None

    def log(self, split: str, step: int, epoch: int, **values) -> None:
        if not self.enabled:
            return
        row = {"split": split, "step": step, "epoch": epoch, **{k: ("" if v is None else v) for k, v in values.items()}}
        self.writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
        self.fh.flush()
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and k != "wall_s":
                    self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        if self.enabled:
            self.fh.close()
            if self.tb is not None:
                self.tb.close()
