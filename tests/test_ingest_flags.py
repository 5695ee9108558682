"""The ingest and import command lines are made from their options dataclasses: one default, one help each."""

from __future__ import annotations

import dataclasses
import re

import pytest

from vtdata.cli import build_parser
from vtdata.importers.vtdexmanip import ImportOptions
from vtdata.ingest.flags import options_from_args
from vtdata.ingest.options import IngestOptions

COMMANDS = {"ingest": (IngestOptions, ["rec"]), "import-vtdexmanip": (ImportOptions, ["tree"])}


def _options(command: str, *flags: str):
    cls, positional = COMMANDS[command]
    args = build_parser().parse_args([command, *positional, "--out", "store", *flags])
    return options_from_args(cls, args, f"vtdata {command}")


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_no_flags_give_the_dataclass_defaults_and_every_field_has_a_flag(command):
    cls, _ = COMMANDS[command]
    assert _options(command) == cls()
    assert all("flag" in f.metadata and f.metadata["flag"]["help"] for f in dataclasses.fields(cls))


def test_ingest_flags_reach_their_fields():
    got = _options("ingest", "--profile", "glove-ros1", "--image-size", "64", "--crop", "none", "--jpeg-quality", "70",
                   "--keep-original", "--threshold", "0.1,0.3", "--calibration", "cal.json", "--tactile-align", "hold",
                   "--clock-offset-ms", "-4.5", "--tolerance-ms", "20", "--task", "lever", "--split-seed", "3",
                   "--val-fraction", "0.5", "--split", "val", "--shard-mb", "1.5")
    assert got == IngestOptions(profile="glove-ros1", image_size=64, crop="none", jpeg_quality=70, keep_original=True,
                                threshold=(0.1, 0.3), calibration="cal.json", tactile_align="hold", clock_offset_ms=-4.5,
                                tolerance_ms=20.0, task="lever", split_seed=3, val_fraction=0.5, split="val",
                                shard_bytes=int(1.5 * (1 << 20)))


def test_import_flags_reach_their_fields():
    got = _options("import-vtdexmanip", "--image-size", "32", "--jpeg-quality", "80", "--threshold", "0.4",
                   "--task", "faucet", "--split-seed", "1", "--val-fraction", "0", "--shard-mb", "2")
    assert got == ImportOptions(image_size=32, jpeg_quality=80, threshold=0.4, task="faucet", split_seed=1,
                                val_fraction=0.0, shard_bytes=2 << 20)


@pytest.mark.parametrize(("command", "flags", "message"), [
    ("ingest", ["--image-size", "8"], "vtdata ingest: --image-size must be within 16..4096"),
    ("ingest", ["--jpeg-quality", "0"], "vtdata ingest: --jpeg-quality must be within 1..100"),
    ("ingest", ["--threshold", "0.2,x"], "vtdata ingest: --threshold '0.2,x': expected a number or 20 comma-separated numbers"),
    ("import-vtdexmanip", ["--image-size", "5000"], "vtdata import-vtdexmanip: --image-size must be within 16..4096"),
    ("import-vtdexmanip", ["--threshold", "nan"], "vtdata import-vtdexmanip: --threshold must be a finite number"),
])
def test_bad_values_exit_naming_the_flag(command, flags, message, capsys):
    """One line on stderr and exit status 2, as argparse's own usage errors."""
    with pytest.raises(SystemExit) as exc:
        _options(command, *flags)
    assert exc.value.code == 2
    assert capsys.readouterr().err == message + "\n"


def test_help_explains_every_flag_with_its_default(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["ingest", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--image-size IMAGE_SIZE stored image size in pixels (square) (default: 224)" in text
    assert "--shard-mb SHARD_MB target shard size in MB (shards close at session boundaries) (default: 256)" in text
    assert "--tactile-align {window-max,hold} tactile per frame" in text and "(default: window-max)" in text
    assert "--keep-original also store the original JPEG of each frame (default: False)" in text


def _help(command: str, capsys) -> str:
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    return " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_states_each_default_once(command, capsys):
    """A help text that says its default in words gets no second "(default: None)" from the formatter."""
    text = _help(command, capsys)
    options = re.split(r" (?=--[a-z])", text.split(" options: ", 1)[1])  # one chunk per flag
    for chunk in options:
        assert len(re.findall(r"\bdefault\b", chunk, re.I)) <= 1, chunk
    if command == "ingest":
        assert "(default: None)" not in text
        assert "glove clock minus camera clock, if known (default: estimated) --tolerance-ms" in text
        assert "task of every session (default: from the recording) --split-seed" in text
        assert "calibration --calibration" in text  # --threshold: its own words, no formatter default
    else:
        assert "task of every session (default: none) --split-seed" in text
    args = build_parser().parse_args([command, "rec", "--out", "store"])  # the hidden defaults still apply
    assert args.task is None and args.threshold is None


def test_split_puts_every_session_of_the_run_there(synth_sessions, tmp_path):
    """--split val: a held-out set ingested on its own lands in val whatever the hash says; the default
    (hash) split leaves the stored options as they were before the flag existed."""
    import json

    import vtdata
    from vtdata.ingest.run import ingest

    paths = [synth_sessions[f].path for f in ("mcap", "ros1")]
    store = tmp_path / "store"
    ingest(paths, store, IngestOptions(image_size=32, val_fraction=0.0), progress=False)
    assert set(vtdata.open(store).sessions.split) == {"train"}
    held = tmp_path / "held"
    ingest(paths, held, IngestOptions(image_size=32, val_fraction=0.0, split="val"), progress=False)
    rows = vtdata.open(held).sessions
    assert set(rows.split) == {"val"}
    assert json.loads(rows.options.iloc[0])["split"] == "val"
    assert "split" not in IngestOptions().fingerprint()
    with pytest.raises(SystemExit):
        _options("ingest", "--split", "test")
