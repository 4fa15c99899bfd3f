#!/usr/bin/env python3
"""Builds the effects' evidence table and the leave-one-scene-out check of their thresholds.

Usage: scripts/effects-evidence.py EVIDENCE_DIR [NDVG_TRAIN]

EVIDENCE_DIR holds one `ndvg-train sweep` folder per scene and effect, trained at the same
schedule with both settings of the effect:
  lm-<scene>/  --axis effects.large_motion=off,on   (view-dependent colour on)
  vd-<scene>/  --axis effects.view_dependent=off    (large motion off; the "on" run is
               lm-<scene>'s large_motion=off run) or =on,off
NDVG_TRAIN's `inspect --data --ckpt` on each scene's coarse checkpoint (of the large
motion off run) gives the measures: silhouette motion and its noise, the motion the coarse
model learned, and the view-dependence excess with its noise and the motion error.

A setting is better for a scene when its test PSNR is over TIE_DB higher. Within TIE_DB:
large motion is a tie (either setting agrees, the two cost the same time); view-dependent
colour's colour grid is better (the same PSNR in less time). Each threshold is fitted on
every scene but one, and the one left out is decided by it: the agreement of those
decisions, and how far each scene lies from its threshold, are what the table reports.
"""
import json
import math
import re
import struct
import subprocess
import sys
from pathlib import Path

TIE_DB = 0.5


def sweep_rows(folder: Path) -> dict:
    path = folder / "sweep.json"
    if not path.exists():
        return {}
    doc = json.loads(path.read_text())
    rows = doc.get("rows", doc if isinstance(doc, list) else [])
    # One row per run: per setting, its runs by seed.
    runs = {}
    for r in rows:
        runs.setdefault(r["setting"], {})[r.get("seed", 0)] = r
    return runs


def paired(on: dict, off: dict):
    """The two settings' means over the seeds both were trained with, and how many."""
    seeds = sorted(set(on) & set(off))
    if not seeds:
        return None
    mean = lambda runs, k: sum(runs[s][k] for s in seeds) / len(seeds)
    return {"on_psnr": mean(on, "test_psnr"), "off_psnr": mean(off, "test_psnr"), "on_s": mean(on, "total_s"), "off_s": mean(off, "total_s"), "seeds": len(seeds)}


def run_dir(folder: Path, setting: str) -> Path:
    slug = re.sub(r"[^A-Za-z0-9.\-]", "_", setting)
    return folder / "runs" / f"{slug}_seed0"


def checkpoint_meta(path: Path) -> dict:
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        return json.loads(f.read(n)).get("__metadata__", {})


def measures(binary: str, run: Path) -> dict:
    """What `auto` measures on the scene of `run` (silhouette motion and its halves) and on
    its coarse checkpoint (the motion the coarse model learned, view dependence), through
    `inspect --data --ckpt`."""
    ckpt = run / "coarse.safetensors"
    if not binary or not ckpt.exists():
        return {}
    meta = checkpoint_meta(ckpt)
    downscale = json.loads(meta["config"])["downscale"]
    r = subprocess.run([binary, "inspect", "--data", meta["data"], "--downscale", str(downscale), "--ckpt", str(ckpt)], capture_output=True, text=True)
    out = {}
    for line in r.stdout.splitlines():
        if line.startswith("silhouettes ") and "{" in line:
            e = json.loads(line[line.index("{"):])
            out["silhouette"] = e["motion"]
            out["silhouette_noise"] = abs(e["motion_halves"][0] - e["motion_halves"][1]) / 2
        m = re.match(r"image size\s+(\d+)x(\d+)", line)
        if m:
            out["size"] = f"{m.group(1)}x{m.group(2)}"
        if line.startswith("{") and "mean_offset" in line:
            e = json.loads(line)
            out["coarse_mean"], out["coarse_p90"] = e["mean_offset"], e["p90_offset"]
        if line.startswith("view ") and "{" in line:
            v = json.loads(line[line.index("{"):])
            out["excess"] = v["excess"]
            halves = v.get("excess_halves", [v["excess"], v["excess"]])
            out["excess_noise"] = abs(halves[0] - halves[1]) / 2
            out["motion_error"] = v.get("motion_error")
    return out


def label(pair: dict, tie: str) -> str:
    d = pair["on_psnr"] - pair["off_psnr"]
    if d > TIE_DB:
        return "on"
    if d < -TIE_DB:
        return "off"
    return tie


def fit(points, default: str):
    """The threshold (decide on from it) with the fewest wrong decisions over `points`
    ((measure, label) with label on/off; ties are left out): of those, the paper's `default`
    (past either end) where it is one, else the middle of the widest gap; None with no
    labelled point."""
    labelled = sorted((m, l) for m, l in points if l in ("on", "off"))
    if not labelled:
        return None
    values = [m for m, _ in labelled]
    # Past either end: never on, or always on.
    lo, hi = -math.inf, math.inf
    candidates = [lo] + [(a + b) / 2 for a, b in zip(values, values[1:]) if b > a] + [hi]
    best = None
    for t in candidates:
        errors = sum((m >= t) != (l == "on") for m, l in labelled)
        gap = min((abs(m - t) for m in values), default=0.0) if math.isfinite(t) else 0.0
        is_default = t == (math.inf if default == "off" else -math.inf)
        key = (errors, not is_default, -gap)
        if best is None or key < best[0]:
            best = (key, t)
    return best[1]


def leave_one_out(rows, measure: str, default: str):
    """Per scene: the threshold fitted without it, its decision (the paper's `default` where
    the other scenes hold no outcome to fit on), whether that agrees with the training
    outcome, and the margin (measure - threshold)."""
    out = []
    for i, r in enumerate(rows):
        if r.get(measure) is None:
            continue
        others = [(o[measure], o["label"]) for j, o in enumerate(rows) if j != i and o.get(measure) is not None]
        t = fit(others, default)
        decided = default if t is None else ("on" if r[measure] >= t else "off")
        agrees = r["label"] in (decided, "either")
        out.append((r["scene"], r[measure], t, decided, r["label"], agrees, None if t is None or math.isinf(t) else r[measure] - t))
    return out


def fmt(v, pct=False):
    if v is None:
        return "-"
    return f"{100 * v:.1f}%" if pct else f"{v:.3f}"


def main(root: Path, binary: str) -> int:
    lm_rows, vd_rows = [], []
    for folder in sorted(root.glob("lm-*")):
        rows = sweep_rows(folder)
        off, on = rows.get("effects.large_motion=off"), rows.get("effects.large_motion=on")
        pair = paired(on or {}, off or {})
        if pair is None:
            continue
        run = run_dir(folder, "effects.large_motion=off")
        r = {"scene": folder.name[3:], **measures(binary, run), **pair}
        r["label"] = label(r, "either")
        lm_rows.append(r)
    for folder in sorted(root.glob("vd-*")):
        scene = folder.name[3:]
        rows = sweep_rows(folder)
        off = rows.get("effects.view_dependent=off")
        on = rows.get("effects.view_dependent=on")
        on_run = run_dir(folder, "effects.view_dependent=on")
        if on is None:
            on = sweep_rows(root / f"lm-{scene}").get("effects.large_motion=off")
            on_run = run_dir(root / f"lm-{scene}", "effects.large_motion=off")
        pair = paired(on or {}, off or {})
        if pair is None:
            continue
        r = {"scene": scene, **measures(binary, on_run), **pair}
        r["label"] = label(r, "off")
        vd_rows.append(r)

    print(f"## Large motion (tie within {TIE_DB} dB: either)\n")
    print("| scene | size | seeds | silhouette motion (noise) | coarse offset mean / p90 | PSNR off | PSNR on | on - off | s off | s on | better |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in lm_rows:
        print(f"| {r['scene']} | {r.get('size', '-')} | {r['seeds']} | {fmt(r.get('silhouette'), True)} ({fmt(r.get('silhouette_noise'), True)}) | {fmt(r.get('coarse_mean'), True)} / {fmt(r.get('coarse_p90'), True)} | {r['off_psnr']:.2f} | {r['on_psnr']:.2f} | {r['on_psnr'] - r['off_psnr']:+.2f} | {r['off_s']:.0f} | {r['on_s']:.0f} | {r['label']} |")
    print(f"\n## View-dependent colour (tie within {TIE_DB} dB: off, the colour grid, is faster)\n")
    print("| scene | size | seeds | excess (noise) | motion error | PSNR on | PSNR off | on - off | s on | s off | better |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in vd_rows:
        print(f"| {r['scene']} | {r.get('size', '-')} | {r['seeds']} | {fmt(r.get('excess'))} ({fmt(r.get('excess_noise'))}) | {fmt(r.get('motion_error'))} | {r['on_psnr']:.2f} | {r['off_psnr']:.2f} | {r['on_psnr'] - r['off_psnr']:+.2f} | {r['on_s']:.0f} | {r['off_s']:.0f} | {r['label']} |")
    for title, rows, names, default in [("Large motion", lm_rows, ["silhouette"], "off"), ("View-dependent colour", vd_rows, ["excess"], "on")]:
        for measure in names:
            loo = leave_one_out(rows, measure, default)
            if not loo:
                continue
            agree = sum(a for *_, a, _ in loo)
            print(f"\n### {title}: `{measure}` left out one scene at a time: {agree} of {len(loo)} agree\n")
            print("| scene | measure | threshold without it | decided | better | agrees | margin |")
            print("|---|---:|---:|---|---|---|---:|")
            for scene, m, t, decided, lab, agrees, margin in loo:
                shown = "none (the paper's default)" if t is None else "above every other scene" if t == math.inf else "below every other scene" if t == -math.inf else f"{t:.3f}"
                gap = "-" if margin is None else f"{margin:+.3f}"
                print(f"| {scene} | {m:.3f} | {shown} | {decided} | {lab} | {'yes' if agrees else 'no'} | {gap} |")
            points = [(r[measure], r["label"]) for r in rows if r.get(measure) is not None]
            t_all = fit(points, default)
            if t_all is None:
                print("\nfitted on every scene: no outcome to fit on (every pair within the tie)")
            elif t_all == math.inf:
                print("\nfitted on every scene: above every scene measured (no scene trained better with it on)")
            elif t_all == -math.inf:
                print("\nfitted on every scene: below every scene measured (every scene trained better with it on)")
            else:
                print(f"\nfitted on every scene: {measure} >= {t_all:.3f}")
            rule = sum(r["label"] in (default, "either") for r in rows)
            print(f"\nthe paper's setting ({default}) everywhere agrees with {rule} of {len(rows)}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else ""))
