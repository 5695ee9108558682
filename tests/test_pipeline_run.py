"""pipelines/run.py: done steps are skipped (and the log says why), --only, --from, --force, --dry-run.

The configs here are tiny TOMLs of ``python -c`` steps that write a file and append their name to a log,
so a test sees exactly which steps ran."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("pipeline_run", ROOT / "pipelines" / "run.py")
runner = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = runner  # dataclasses look their module up
_spec.loader.exec_module(runner)

# each step appends its name to OUT/log; `make` writes OUT/a.txt (its --out), `tree` OUT/d/f (declared outputs)
MAKE = ("import sys, pathlib; p = pathlib.Path(sys.argv[2]); p.write_text('a'); "
        "open(p.parent / 'log', 'a').write('make\\n')")
CHECK = "import sys; open(sys.argv[1] + '/log', 'a').write('check\\n')"
TREE = ("import sys, pathlib; d = pathlib.Path(sys.argv[1], 'd'); d.mkdir(exist_ok=True); (d / 'f').write_text('f'); "
        "open(sys.argv[1] + '/log', 'a').write('tree\\n')")


def q(value) -> str:
    """A TOML basic string (JSON's escapes are TOML's)."""
    return json.dumps(str(value))


def config(tmp_path: Path, make: str = MAKE, tree: str = TREE) -> Path:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    text = f"""name = "tiny"
description = "three cheap steps"

[vars]
out = {q(out)}

[[steps]]
name = "make"
run = ["python", "-c", {q(make)}, "--out", "{{out}}/a.txt"]

[[steps]]
name = "check"
run = ["python", "-c", {q(CHECK)}, "{{out}}"]

[[steps]]
name = "tree"
outputs = ["{{out}}/d"]
run = ["python", "-c", {q(tree)}, "{{out}}"]
"""
    path = tmp_path / "tiny.toml"
    path.write_text(text, encoding="utf-8")
    return path


def ran(tmp_path: Path) -> list[str]:
    log = tmp_path / "out" / "log"
    names = log.read_text().split() if log.exists() else []
    log.unlink(missing_ok=True)
    return names


def step_line(output: str, name: str) -> str:
    return next(line for line in output.splitlines() if line.split(": ")[0].endswith(f"] {name}"))


def test_a_second_run_skips_the_done_steps_and_says_why(tmp_path, capfd):
    cfg = config(tmp_path)
    assert runner.main([str(cfg)]) == 0
    assert ran(tmp_path) == ["make", "check", "tree"]
    first = capfd.readouterr().out
    assert "make: runs: no record that it finished" in first
    assert (tmp_path / "out" / "pipeline-tiny.json").is_file()

    assert runner.main([str(cfg)]) == 0
    assert ran(tmp_path) == []
    out = capfd.readouterr().out
    for name in ("make", "check", "tree"):
        assert ": skipped: done " in step_line(out, name)
    assert "a.txt in place" in step_line(out, "make") and "/d in place" in step_line(out, "tree")
    assert "0 step(s) ran, 3 skipped as done" in out


def test_a_missing_output_reruns_its_step_and_the_checks_after_it(tmp_path, capfd):
    cfg = config(tmp_path)
    runner.main([str(cfg)])
    ran(tmp_path)
    (tmp_path / "out" / "a.txt").unlink()
    capfd.readouterr()
    assert runner.main([str(cfg)]) == 0
    assert ran(tmp_path) == ["make", "check"]  # check writes nothing: it reruns after a step that ran
    out = capfd.readouterr().out
    assert "a.txt is missing" in step_line(out, "make")
    assert "make ran now" in step_line(out, "check")
    assert "skipped" in step_line(out, "tree") and "--force tree" in step_line(out, "tree")


def test_only_from_and_force(tmp_path, capfd):
    cfg = config(tmp_path)
    runner.main([str(cfg)])
    ran(tmp_path)
    capfd.readouterr()

    assert runner.main([str(cfg), "--only", "tree"]) == 0
    assert ran(tmp_path) == ["tree"]
    out = capfd.readouterr().out
    assert "left out (--only tree)" in step_line(out, "make") and "--only tree" in step_line(out, "tree")

    assert runner.main([str(cfg), "--from", "check"]) == 0
    assert ran(tmp_path) == ["check"]  # check runs (named), tree is done
    out = capfd.readouterr().out
    assert "left out (--from check)" in step_line(out, "make")

    assert runner.main([str(cfg), "--force", "make", "--force", "tree"]) == 0
    assert ran(tmp_path) == ["make", "check", "tree"]
    assert "runs: --force" in step_line(capfd.readouterr().out, "make")

    with pytest.raises(SystemExit, match="no such step"):
        runner.main([str(cfg), "--force", "nope"])
    with pytest.raises(SystemExit, match="not among the --only steps"):
        runner.main([str(cfg), "--only", "tree", "--force", "make"])


def test_a_changed_command_reruns_its_step(tmp_path, capfd):
    runner.main([str(config(tmp_path))])
    ran(tmp_path)
    capfd.readouterr()
    cfg = config(tmp_path, make=MAKE.replace("write_text('a')", "write_text('b')"))
    assert runner.main([str(cfg)]) == 0
    assert ran(tmp_path) == ["make", "check"]
    assert "its command changed" in step_line(capfd.readouterr().out, "make")
    assert (tmp_path / "out" / "a.txt").read_text() == "b"


def test_a_failed_step_is_not_done_and_a_run_again_continues_there(tmp_path, capfd):
    cfg = config(tmp_path, tree="import sys; sys.exit(3)")
    assert runner.main([str(cfg)]) == 3
    assert ran(tmp_path) == ["make", "check"]
    assert "step 'tree' failed (exit 3)" in capfd.readouterr().err
    assert "tree" not in json.loads((tmp_path / "out" / "pipeline-tiny.json").read_text())["steps"]
    cfg = config(tmp_path)
    assert runner.main([str(cfg)]) == 0
    assert ran(tmp_path) == ["tree"]


def test_dry_run_runs_nothing_and_shows_the_flags_of_force_and_resume(tmp_path, capfd):
    out = tmp_path / "out"
    (out / "mae").mkdir(parents=True)
    (out / "mae" / "latest.json").write_text('{"checkpoint": "checkpoints/step_00000010"}')
    cfg = tmp_path / "tools.toml"
    cfg.write_text(f"""name = "tools"
[vars]
out = {q(out)}
[[steps]]
name = "ingest"
run = ["vtdata", "ingest", "{{out}}/recordings", "--out", "{{out}}/store"]
[[steps]]
name = "pretrain"
run = ["vtmae", "train", "--data", "{{out}}/store", "--out", "{{out}}/mae"]
[[steps]]
name = "expert"
run = ["vtpolicy", "train-expert", "--task", "lever", "--out", "{{out}}/expert", "--overwrite"]
""")
    assert runner.main([str(cfg), "--dry-run"]) == 0
    text = capfd.readouterr().out
    assert "would run" in step_line(text, "ingest")
    assert "continues the run in" in step_line(text, "pretrain") and f"--out {out}/mae --resume" in text
    assert runner.main([str(cfg), "--dry-run", "--force", "ingest", "--force", "pretrain", "--force", "expert"]) == 0
    text = capfd.readouterr().out
    assert f"--out {out}/store --force" in text and f"--out {out}/mae --overwrite" in text
    commands = [line for line in text.splitlines() if line.startswith("  ")]
    assert [c.count("--overwrite") for c in commands] == [0, 1, 1]  # expert has it already: not twice
    assert not (out / "pipeline-tools.json").exists() and not (out / "store").exists()


def test_output_problems(tmp_path):
    assert "missing" in runner.output_problem(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    assert "empty" in runner.output_problem(tmp_path / "empty")
    run = tmp_path / "run"
    run.mkdir()
    (run / "latest.json").write_text('{"checkpoint": "checkpoints/step_1"}')
    assert "names checkpoints/step_1, which is missing" in runner.output_problem(run)
    (run / "checkpoints" / "step_1").mkdir(parents=True)
    assert runner.output_problem(run) is None
    store = tmp_path / "store"
    store.mkdir()
    (store / "manifest.json").write_text('{"format": "vtdex-store"}')
    assert runner.output_problem(store).startswith(f"{store}:")


def test_the_end_of_a_run_says_where_its_results_are(tmp_path, capfd):
    cfg = config(tmp_path)
    cfg.write_text(cfg.read_text() + '\n[[results]]\npath = "{out}/d"\nabout = "the tree"\n\n'
                   '[[results]]\npath = "{out}/nothing.png"\n', encoding="utf-8")
    assert runner.main([str(cfg)]) == 0
    tail = capfd.readouterr().out.split("where to look:")[1].splitlines()
    assert tail[1].split() == [str(tmp_path / "out" / "d"), "the", "tree"]
    assert tail[2].split() == [str(tmp_path / "out" / "nothing.png"), "(missing)"]


@pytest.mark.parametrize("path", sorted((ROOT / "pipelines").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads_and_its_commands_parse(path):
    """Each step of every config in pipelines/ is a command its CLI's own parser accepts (a mistyped flag
    or variable would otherwise show only when the step runs, possibly hours into a study)."""
    import importlib

    cfg = runner.load(path, [])
    assert cfg["steps"] and cfg["description"]
    for step in cfg["steps"]:
        prog, *args = step.argv
        if prog == "python":
            assert (ROOT / args[0]).is_file() or args[0] in ("-c", "-m"), f"{step.name}: {args[0]} not found"
            continue
        parser = importlib.import_module(runner.ENTRY[prog]).build_parser()
        try:
            parser.parse_args(args)
        except SystemExit:
            pytest.fail(f"{path.name}: step {step.name!r}: {prog} does not accept {' '.join(args)}")


def test_runners_side_by_side_keep_each_others_records(tmp_path, capfd):
    """Two ``--only`` lanes of one config: each started before the other finished a step, and each
    records its step into the file as it is then."""
    path = config(tmp_path)
    a, b = runner.State(tmp_path / "out" / "state.json"), runner.State(tmp_path / "out" / "state.json")
    steps = {s.name: s for s in runner.load(path, [])["steps"]}
    a.finished(steps["make"], 1.0)
    b.finished(steps["check"], 2.0)  # b read the file before a's record
    a.drop("tree")
    assert set(runner.State(tmp_path / "out" / "state.json").steps) == {"make", "check"}
    b.drop("make")
    assert set(runner.State(tmp_path / "out" / "state.json").steps) == {"check"}
