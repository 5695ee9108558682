"""``vtpolicy ship-expert``: a trained expert and its evaluation as a small, loadable asset folder.

An asset folder (``assets/experts/<task>/``) holds what ``vtpolicy.load``, ``vtpolicy eval`` and
``vtpolicy distill`` read (``policy.json``, ``policy.safetensors``; nothing pickled, no optimiser state),
the training provenance (``provenance.json``: command, commit, packages) and the evaluation of that very
policy (``evaluation.json`` from ``vtpolicy eval``'s summary, ``evaluation.md`` its table). The index of
all shipped experts is ``assets/experts.md`` (beside the folder, so that ``assets/experts/*`` names
policies only), rewritten on every ship.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

from vtdata.jsonio import write_json
from vtpolicy import policy as policy_io

MAX_BYTES = 2_000_000
"""An asset expert's files together stay below this (bytes): small enough to keep in the repository."""
EVAL_JSON, EVAL_MD = "evaluation.json", "evaluation.md"
FILES = (policy_io.POLICY_JSON, policy_io.WEIGHTS, policy_io.PROVENANCE)


class ShipError(ValueError):
    pass


def ship(policy: str | Path, evaluation: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Copy the policy ``policy`` names and the evaluation in ``evaluation`` (a ``vtpolicy eval --out``
    folder that evaluated this policy alone) into ``out``; returns ``out``."""
    src = policy_io.resolve(policy)
    policy_io.load(src)  # a policy that does not load is never shipped
    ev = Path(evaluation)
    try:
        summary = json.loads((ev / "summary.json").read_text(encoding="utf-8"))
        evaluated = [Path(p).resolve() for p in summary["policies"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ShipError(f"{ev}/summary.json: expected the summary of a `vtpolicy eval --out` folder ({e})") from None
    if evaluated != [src.resolve()]:
        raise ShipError(f"{ev}/summary.json evaluated {', '.join(map(str, evaluated))}, not {src} alone: "
                        f"evaluate the policy to ship with `vtpolicy eval --policy {policy} --out ...`")
    size = sum((src / f).stat().st_size for f in FILES)
    if size >= MAX_BYTES:
        raise ShipError(f"{src}: {size} bytes, over the {MAX_BYTES}-byte limit of a shipped expert")
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise ShipError(f"{out} exists: pass --overwrite to replace it")
        if not (out / policy_io.POLICY_JSON).is_file():
            raise ShipError(f"{out} exists and holds no policy: refusing to replace it")
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in FILES:
        shutil.copyfile(src / f, tmp / f)
    summary["policies"] = [out.name]
    step = src.name.removeprefix("step_")
    summary["shipped_from"] = {"policy": str(src), "step": int(step) if step.isdigit() else None}
    for row in summary.get("results", []):
        row["config"] = out.name
    write_json(tmp / EVAL_JSON, summary, newline=True, strict=False)
    md = (ev / "results.md").read_text(encoding="utf-8") if (ev / "results.md").is_file() else ""
    (tmp / EVAL_MD).write_text(md, encoding="utf-8")
    policy_io.load(tmp)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    write_index(out.parent)
    return out


def _cell(results: list[dict], task: str, split: str) -> str:
    for r in results:
        if r.get("task") == task and r.get("split") == split:
            return f"{r['success']:.2f} ± {r['success_se']:.2f}"
    return "–"


def write_index(root: str | Path) -> Path:
    """``<root>.md`` (e.g. ``assets/experts.md``): one row per shipped expert in ``root``."""
    root = Path(root)
    rows = []
    for d in sorted(p for p in root.iterdir() if (p / policy_io.POLICY_JSON).is_file()):
        c = json.loads((d / policy_io.POLICY_JSON).read_text(encoding="utf-8"))
        ev = json.loads((d / EVAL_JSON).read_text(encoding="utf-8")) if (d / EVAL_JSON).is_file() else {}
        prov = json.loads((d / policy_io.PROVENANCE).read_text(encoding="utf-8"))
        res, task = ev.get("results", []), c["tasks"][0]
        speed = c["env"].get("max_joint_speed")
        kb = sum((d / f).stat().st_size for f in FILES) / 1000
        steps = (ev.get("shipped_from") or {}).get("step") or c["training"]["steps"]  # a run stopped early: its checkpoint's
        rows.append(f"| `{d.name}` | {', '.join(c['tasks'])} | {c['obs']['type']} | {steps:,} | "
                    f"{c['training']['seed']} | {'none' if speed is None else f'{speed:g} rad/s'} | "
                    f"{_cell(res, task, 'train')} | {_cell(res, task, 'heldout')} | "
                    f"{','.join(map(str, ev.get('seeds', [])))} × {ev.get('episodes', '–')} | {kb:.0f} kB | "
                    f"`{' '.join(prov.get('command', []))}` |")
    text = (f"# Shipped experts (`{root.name}/`)\n\n"
            "Written by `vtpolicy ship-expert`; each folder loads with `vtpolicy.load` and distils with "
            f"`vtpolicy distill --experts {root.as_posix()}/*`. Success ± SE over the evaluation seeds "
            "(deterministic actions, randomisation off); each folder's `evaluation.md` has the full table and "
            "`provenance.json` the commit and packages it was trained with.\n\n"
            "| expert | task | obs | steps trained | seed | joint speed limit | train objects | held-out objects | "
            "eval seeds × episodes | size | trained by |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
            + "\n".join(rows) + "\n")
    index = root.with_name(root.name + ".md")
    index.write_text(text, encoding="utf-8")
    return index


def register(sub) -> None:
    import argparse

    p = sub.add_parser("ship-expert", help="copy a trained expert and its evaluation into an asset folder",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, metavar="RUN", help="an expert run or policy directory")
    p.add_argument("--eval", required=True, metavar="EVAL_DIR",
                   help="the `vtpolicy eval --out` folder of this policy alone")
    p.add_argument("--out", required=True, metavar="DIR", help="the asset folder, e.g. assets/experts/lever")
    p.add_argument("--overwrite", action="store_true", help="replace a shipped expert already in --out")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        out = ship(args.policy, args.eval, args.out, args.overwrite)
    except (ShipError, policy_io.PolicyError, FileNotFoundError) as e:
        print(f"vtpolicy ship-expert: {e}", file=sys.stderr)
        return 2
    print(f"{out}: shipped ({sum((out / f).stat().st_size for f in FILES) / 1000:.0f} kB); index {out.parent}.md")
    return 0
