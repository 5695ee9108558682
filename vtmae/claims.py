"""The representation claims of a study folder, each with its paired-seed interval and a verdict.

    python -m vtmae.claims runs/touch/glove [--out runs/touch/glove/claims]

A study folder holds, per seed S, VT, V and T runs of equal budget (``run_VT_sS``, ``run_V_sS``,
``run_T_sS``: ``vtmae train``), their probes (``probe/vt_drop_sS``: the VT model with ``--drop tactile``;
``probe/v_sS``), optionally ``headroom_s*/headroom.json`` (``vtmae headroom``) and ``attention_lift.json``
(``benchmarks/attention_lift.py --reuse`` on the same runs). The claims, on the held-out (val) sessions:

1. masked tactile accuracy beyond the per-sensor majority learnable from train, for VT and for T;
2. the contact probe from VT's image-only h_IPL beats V's (paired by seed), and how it stands against
   the headroom (a supervised CNN on the pixels);
3. the attention lift of VT beats V's (last block and rollout).

A claim holds when the 95 % Student-t interval of the per-seed (paired) differences lies above 0. It does not
hold otherwise: "not established" when the interval spans 0, "the opposite" when it lies below 0.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from vtdata.jsonio import write_json
from vtmae.analysis import paired_interval


def _seeds(study: Path) -> list[int]:
    return sorted(int(p.name.rsplit("_s", 1)[1]) for p in study.glob("run_VT_s*") if p.name.rsplit("_s", 1)[1].isdigit())


def _last_val(run: Path) -> dict | None:
    """The last val row of a finished run's metrics.csv (the masked-tactile accuracy and its baselines)."""
    path = run / "metrics.csv"
    if not path.is_file() or not (run / "summary.json").is_file():  # summary.json: written when the run ends
        return None
    rows = [r for r in csv.DictReader(path.open(encoding="utf-8")) if r["split"] == "val"]
    return rows[-1] if rows else None


def _json(path: Path) -> dict | None:
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def _verdict(ci: dict) -> str:
    if ci["low"] is None:
        return "does not hold (not established: fewer than 2 seeds)"
    if ci["low"] > 0:
        return "holds"
    if ci["high"] < 0:
        return "does not hold (the opposite: the interval is below 0)"
    return "does not hold (not established: the interval spans 0)"


def _claim(name: str, diffs: list[float], per_seed: list, what: str) -> dict:
    ci = paired_interval(diffs)
    return {"claim": name, "what": what, "per_seed": per_seed, "diffs": diffs, **ci, "verdict": _verdict(ci)}


def study_claims(study: str | Path) -> dict:
    study = Path(study)
    seeds = _seeds(study)
    if not seeds:
        raise ValueError(f"{study}: no run_VT_sS folders; expected a study folder (see python -m vtmae.claims --help)")
    claims, notes = [], []
    for mod in ("VT", "T"):
        margins, rows = [], []
        for s in seeds:
            r = _last_val(study / f"run_{mod}_s{s}")
            if r is None or not r.get("tactile_acc"):
                notes.append(f"run_{mod}_s{s}: not finished, or no val tactile accuracy")
                continue
            acc, base = float(r["tactile_acc"]), float(r["train_prior_majority_acc"])
            margins.append(acc - base)
            rows.append({"seed": s, "acc": acc, "majority": base, "step": int(r["step"])})
        claims.append(_claim(f"{mod}: masked tactile beyond the per-sensor majority", margins, rows,
                             "masked tactile accuracy minus the per-sensor majority learnable from train (val sessions)"))
    vt, v, rows = [], [], []
    for s in seeds:
        a, b = _json(study / "probe" / f"vt_drop_s{s}" / "probe.json"), _json(study / "probe" / f"v_s{s}" / "probe.json")
        if a is None or b is None:
            notes.append(f"seed {s}: a probe is missing (probe/vt_drop_s{s}, probe/v_s{s})")
            continue
        vt.append(a["contact"]["mean_auroc"])
        v.append(b["contact"]["mean_auroc"])
        rows.append({"seed": s, "vt_drop_tactile": vt[-1], "v": v[-1]})
    claims.append(_claim("VT's image-only h_IPL reads contact better than V's", [x - y for x, y in zip(vt, v)], rows,
                         "contact probe, mean AUROC over pads: VT --drop tactile minus V, paired by seed"))
    headroom = [h for h in (_json(p) for p in sorted(study.glob("headroom_s*/headroom.json"))) if h]
    if headroom:
        px = [h["variants"]["pixels"]["mean_auroc"] for h in headroom if "pixels" in h["variants"]]
        both = [h["variants"]["pixels+pads"]["mean_auroc"] for h in headroom if "pixels+pads" in h["variants"]]
        pads = [h["variants"]["pads"]["mean_auroc"] for h in headroom if "pads" in h["variants"]]
        headroom_row = {"seeds": [h["seed"] for h in headroom], "pixels": px, "pads": pads, "pixels+pads": both}
    else:
        headroom_row = None
        notes.append("no headroom_s*/headroom.json: run vtmae headroom on the study's store")
    lift = _json(study / "attention_lift.json")
    if lift is not None:
        for kind in ("last", "rollout"):
            per = [r["paired"][f"trained/{kind}"]["vt_minus_v_mean"] for r in lift["per_seed"]]
            c = _claim(f"attention lift VT > V ({kind})", per, [{"seed": r["seed"], "vt_minus_v": x}
                                                                 for r, x in zip(lift["per_seed"], per)],
                       f"IPL attention lift on hand and object ({kind}), VT minus V, paired by seed (val frames)")
            c["pooled_sessions"] = lift["pooled"][kind]
            claims.append(c)
    else:
        notes.append("no attention_lift.json: run benchmarks/attention_lift.py --reuse on the study's runs")
    return {"study": str(study), "seeds": seeds, "claims": claims, "headroom": headroom_row,
            "probe_means": {"vt_drop_tactile": vt, "v": v}, "notes": notes}


def markdown(result: dict) -> str:
    f = lambda x: "n/a" if x is None else f"{x:+.3f}"  # noqa: E731
    lines = [f"Study `{result['study']}`, seeds {', '.join(map(str, result['seeds']))} (95 % Student-t intervals "
             "of the per-seed paired differences)", "",
             "| claim | mean | 95 % interval | per seed | verdict |", "|---|---|---|---|---|"]
    for c in result["claims"]:
        per = ", ".join(f(d) for d in c["diffs"])
        ci = "n/a" if c["low"] is None else f"[{c['low']:+.3f}, {c['high']:+.3f}]"
        lines.append(f"| {c['claim']} | {f(c['mean'])} | {ci} | {per} | {c['verdict']} |")
    h = result["headroom"]
    if h:
        m = lambda v: ", ".join(f"{x:.3f}" for x in v)  # noqa: E731
        lines += ["", f"Headroom (supervised CNN, mean AUROC on val): pixels {m(h['pixels'])}; half the pads "
                      f"{m(h['pads'])}; pixels + half the pads {m(h['pixels+pads'])}. Probes: VT --drop tactile "
                      f"{m(result['probe_means']['vt_drop_tactile'])}; V {m(result['probe_means']['v'])}."]
    lines += [f"- {n}" for n in result["notes"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vtmae.claims", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", help="a study folder (run_VT_sS, run_V_sS, run_T_sS, probe/, headroom_s*/)")
    ap.add_argument("--out", default=None, help="folder for claims.json and claims.md (default: the study folder)")
    args = ap.parse_args(argv)
    try:
        result = study_claims(args.study)
    except (ValueError, OSError) as exc:
        print(f"vtmae.claims: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or args.study)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "claims.json", result, strict=False)
    text = markdown(result)
    (out / "claims.md").write_text(text, encoding="utf-8")
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
