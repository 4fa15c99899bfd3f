#!/usr/bin/env python3
"""Builds the effects' evidence table and the leave-one-scene-out check of their thresholds.

Usage: scripts/effects-evidence.py [--save] [EVIDENCE_DIR [NDVG_TRAIN]]

The record of every pair measured so far is docs/effects-evidence.json (runs: effect,
scene, image size, setting, seed, test PSNR, seconds; measures per scene and size). The
tables are printed from it, with the sweeps in EVIDENCE_DIR added (`--save` writes them
into the record). EVIDENCE_DIR holds one `ndvg-train sweep` folder per scene and effect,
trained at the same schedule with both settings of the effect:
  lm-<scene>/     --axis effects.large_motion=off,on   (view-dependent colour on)
  vd-<scene>/     --axis effects.view_dependent=off    (large motion off; the "on" run is
                  lm-<scene>'s large_motion=off run of the same seed) or =on,off
  vd<N>-<scene>/  the same at another image size (the scene's name is what follows "-")
Later seeds go into the same folder (`sweep --first-seed 1`). NDVG_TRAIN's
`inspect --data [--ckpt]` on each scene (and its coarse checkpoint of the large motion off
run) gives the measures: silhouette motion and its noise, the motion the coarse model
learned, and the view-dependence excess with its noise and the motion error.

A setting is better for a scene when its test PSNR, averaged over the seeds both settings
were trained with, is over TIE_DB higher. Within TIE_DB: large motion is a tie (either
setting agrees, the two cost the same time); view-dependent colour's colour grid is better
(the same PSNR in less time). Each threshold is fitted on every scene but one, and the one
left out is decided by it: the agreement of those decisions, and how far each scene lies
from its threshold, are what the tables report (view dependence per image size).
"""
import datetime
import json
import math
import re
import struct
import subprocess
import sys
from pathlib import Path

TIE_DB = 0.5


RECORD = Path(__file__).resolve().parent.parent / "docs" / "effects-evidence.json"
SETTINGS = {"large_motion": ("off", "on"), "view_dependent": ("on", "off")}


def sweep_rows(folder: Path) -> list:
    path = folder / "sweep.json"
    if not path.exists():
        return []
    doc = json.loads(path.read_text())
    return doc.get("rows", doc if isinstance(doc, list) else [])


def run_dir(folder: Path, setting: str, seed: int) -> Path:
    slug = re.sub(r"[^A-Za-z0-9.\-]", "_", setting)
    return folder / "runs" / f"{slug}_seed{seed}"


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


def collect(root: Path, binary: str):
    """The runs and measures of the sweeps under `root`, as record entries."""
    runs, found = [], {}
    source = f"sweep in {root} saved {datetime.date.today().isoformat()}"
    for folder in sorted(root.glob("lm-*")) + sorted(root.glob("vd*-*")):
        effect = "large_motion" if folder.name.startswith("lm-") else "view_dependent"
        scene = folder.name.split("-", 1)[1]
        rows = [(r, r["setting"].split("=", 1)[1]) for r in sweep_rows(folder)]
        if effect == "view_dependent" and not any(v == "on" for _, v in rows):
            # The colour MLP's run is the large-motion sweep's "off" run.
            lm = root / f"lm-{scene}"
            rows += [(dict(r, _folder=lm), "on") for r in sweep_rows(lm) if r["setting"] == "effects.large_motion=off"]
        for r, value in rows:
            run = run_dir(r.get("_folder", folder), r["setting"], r.get("seed", 0))
            if run not in found:
                found[run] = measures(binary, run)
            size = found[run].get("size")
            if size is None:
                print(f"note: {run} has no coarse checkpoint to measure; left out", file=sys.stderr)
                continue
            runs.append({"effect": effect, "scene": scene, "size": size, "setting": value, "seed": r.get("seed", 0), "test_psnr": r["test_psnr"], "total_s": r["total_s"], "source": source})
    measured = {}
    for run, m in found.items():
        if m.get("size"):
            key = f"{run.parent.parent.name.split('-', 1)[1]}@{m['size']}"
            measured.setdefault(key, {}).update({k: v for k, v in m.items() if k != "size"}, source=source)
    return runs, measured


def merge(record: dict, runs: list, measured: dict) -> dict:
    """`record` with `runs` replacing the entries of the same effect, scene, size, setting
    and seed, and `measured` updating the measures of the same scene and size."""
    key = lambda r: (r["effect"], r["scene"], r["size"], r["setting"], r["seed"])
    merged = {key(r): r for r in record.get("runs", [])}
    merged.update({key(r): r for r in runs})
    out = dict(record, runs=sorted(merged.values(), key=key))
    m = {k: dict(v) for k, v in record.get("measures", {}).items()}
    for k, v in measured.items():
        m.setdefault(k, {}).update(v)
    out["measures"] = dict(sorted(m.items()))
    return out


def pairs(record: dict, effect: str):
    """Per scene and size: both settings' means over the seeds both were trained with."""
    first, second = SETTINGS[effect]
    by = {}
    for r in record["runs"]:
        if r["effect"] == effect:
            by.setdefault((r["scene"], r["size"]), {}).setdefault(r["setting"], {})[r["seed"]] = r
    out = []
    for (scene, size), settings in sorted(by.items()):
        on, off = settings.get("on", {}), settings.get("off", {})
        seeds = sorted(set(on) & set(off))
        if not seeds:
            continue
        mean = lambda runs, k: None if any(runs[s][k] is None for s in seeds) else sum(runs[s][k] for s in seeds) / len(seeds)
        spread = max(abs((on[s]["test_psnr"] - off[s]["test_psnr"]) - (on[seeds[0]]["test_psnr"] - off[seeds[0]]["test_psnr"])) for s in seeds)
        row = {"scene": scene, "size": size, "seeds": len(seeds), "on_psnr": mean(on, "test_psnr"), "off_psnr": mean(off, "test_psnr"), "on_s": mean(on, "total_s"), "off_s": mean(off, "total_s"), "seed_spread": spread if len(seeds) > 1 else None}
        row.update(record.get("measures", {}).get(f"{scene}@{size}", {}))
        out.append(row)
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


def secs(v):
    return "-" if v is None else f"{v:.0f}"


def print_pairs(rows, effect):
    first, second = SETTINGS[effect]
    if effect == "large_motion":
        print(f"## Large motion (tie within {TIE_DB} dB: either)\n")
        print("| scene | size | seeds | silhouette motion (noise) | coarse offset mean / p90 | PSNR off | PSNR on | on - off (seed spread) | s off | s on | better |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    else:
        print(f"\n## View-dependent colour (tie within {TIE_DB} dB: off, the colour grid, is faster)\n")
        print("| scene | size | seeds | excess (noise) | motion error | PSNR on | PSNR off | on - off (seed spread) | s on | s off | better |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        d = r["on_psnr"] - r["off_psnr"]
        spread = "" if r["seed_spread"] is None else f" ({r['seed_spread']:.2f})"
        a, b = (r[f"{first}_psnr"], r[f"{second}_psnr"])
        sa, sb = secs(r[f"{first}_s"]), secs(r[f"{second}_s"])
        if effect == "large_motion":
            m = f"{fmt(r.get('silhouette'), True)} ({fmt(r.get('silhouette_noise'), True)}) | {fmt(r.get('coarse_mean'), True)} / {fmt(r.get('coarse_p90'), True)}"
        else:
            m = f"{fmt(r.get('excess'))} ({fmt(r.get('excess_noise'))}) | {fmt(r.get('motion_error'))}"
        print(f"| {r['scene']} | {r['size']} | {r['seeds']} | {m} | {a:.2f} | {b:.2f} | {d:+.2f}{spread} | {sa} | {sb} | {r['label']} |")


def print_loo(title, rows, measure, default):
    loo = leave_one_out(rows, measure, default)
    if not loo:
        return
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
        print("\nfitted on every scene: above every scene measured (none trained better with it on)")
    elif t_all == -math.inf:
        print("\nfitted on every scene: below every scene measured (every scene trained better with it on)")
    else:
        print(f"\nfitted on every scene: {measure} >= {t_all:.3f}")
    rule = sum(r["label"] in (default, "either") for r in rows)
    print(f"\nthe paper's setting ({default}) everywhere agrees with {rule} of {len(rows)}")


def main(argv) -> int:
    save = "--save" in argv
    args = [a for a in argv if a != "--save"]
    record = json.loads(RECORD.read_text()) if RECORD.exists() else {"runs": [], "measures": {}}
    if args:
        runs, measured = collect(Path(args[0]), args[1] if len(args) > 1 else "")
        record = merge(record, runs, measured)
        if save:
            RECORD.write_text(json.dumps(record, indent=1) + "\n")
            print(f"saved {len(runs)} runs into {RECORD}", file=sys.stderr)
    lm = pairs(record, "large_motion")
    for r in lm:
        r["label"] = label(r, "either")
    vd = pairs(record, "view_dependent")
    for r in vd:
        r["label"] = label(r, "off")
    print_pairs(lm, "large_motion")
    print_pairs(vd, "view_dependent")
    print_loo("Large motion", lm, "silhouette", "off")
    for size in sorted({r["size"] for r in vd}):
        print_loo(f"View-dependent colour at {size}", [r for r in vd if r["size"] == size], "excess", "on")
    return 0


if __name__ == "__main__":
    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        print(__doc__)
        sys.exit(0)
    sys.exit(main(sys.argv[1:]))
