#!/usr/bin/env python3
"""Checks that no module of ndvg-core imports a layer above its own.

Usage: scripts/layers.py [--strict]

Layers, lowest first (a module may use its own layer and those below):
  0 shared, error          types every layer shares, and the library's error type
  1 gpu, metrics, checkpoint, data
  2 kernels, reference     kernel wrappers and their f64 twins
  3 model
  4 render
  5 train, export
Every `crate::<module>` path in a file (use lines and paths in code alike) is an import of
that module. Prints each upward import with its file and line; with --strict, exits 1 where
there is one. Also lists files of one module that import each other (two-file circles).
"""
import re
import sys
from pathlib import Path

LAYERS = {"shared": 0, "error": 0, "gpu": 1, "metrics": 1, "checkpoint": 1, "data": 1, "kernels": 2, "reference": 2, "model": 3, "render": 4, "train": 5, "export": 5}
ROOT = Path(__file__).resolve().parent.parent / "crates" / "ndvg-core" / "src"
PATH = re.compile(r"\bcrate::([a-z_]+)(?:::([a-z_]+))?")


def module_of(f: Path) -> str:
    rel = f.relative_to(ROOT)
    return rel.parts[0].removesuffix(".rs")


def main(strict: bool) -> int:
    upward, edges = [], {}
    for f in sorted(ROOT.rglob("*.rs")):
        here = module_of(f)
        if here not in LAYERS:
            continue
        in_tests = False
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if line.startswith("#[cfg(test)]"):
                in_tests = True
            if in_tests or line.lstrip().startswith("//"):
                continue
            for m in PATH.finditer(line):
                there = m.group(1)
                if there in LAYERS and LAYERS[there] > LAYERS[here]:
                    upward.append(f"{f.relative_to(ROOT.parent.parent.parent)}:{n}: {here} (layer {LAYERS[here]}) uses crate::{there} (layer {LAYERS[there]})")
                if there == here and m.group(2):
                    edges.setdefault(f, set()).add(m.group(2))
    for line in upward:
        print(line)
    circles = []
    for f, targets in edges.items():
        name = f.stem
        for t in targets:
            other = f.parent / f"{t}.rs"
            if other in edges and name in edges[other] and str(f) < str(other):
                circles.append(f"{f.relative_to(ROOT.parent.parent.parent)} <-> {other.relative_to(ROOT.parent.parent.parent)}")
    for c in circles:
        print(f"circle: {c}")
    print(f"{len(upward)} upward imports, {len(circles)} two-file circles", file=sys.stderr)
    return 1 if strict and (upward or circles) else 0


if __name__ == "__main__":
    sys.exit(main("--strict" in sys.argv[1:]))
