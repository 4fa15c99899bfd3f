#!/usr/bin/env python3
"""Prints the seconds each test binary took, from cargo-nextest's JUnit report.

Usage: scripts/test-times.py target/nextest/ci/junit.xml

A binary's time is the sum of its tests' times (each test runs in its own process), so the
table shows where a test run's CPU time goes, the slowest binary first, then the five
slowest tests, and last the counts of passed and failed tests.
"""
import sys
import xml.etree.ElementTree as ET
from collections import defaultdict


def main(path: str) -> int:
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        print(f"test-times: cannot read {path}: {e}", file=sys.stderr)
        return 1
    per_binary = defaultdict(lambda: [0, 0.0])
    tests = []
    failed = 0
    for case in root.iter("testcase"):
        failed += case.find("failure") is not None or case.find("error") is not None
        binary = case.get("classname", "?")
        seconds = float(case.get("time", "0") or 0)
        per_binary[binary][0] += 1
        per_binary[binary][1] += seconds
        tests.append((seconds, f"{binary} {case.get('name', '?')}"))
    print(f"{'test binary':<40} {'tests':>5} {'seconds':>9}")
    for binary, (count, seconds) in sorted(per_binary.items(), key=lambda kv: -kv[1][1]):
        print(f"{binary:<40} {count:>5} {seconds:>9.1f}")
    total = sum(s for _, s in per_binary.values())
    print(f"{'all':<40} {len(tests):>5} {total:>9.1f}")
    print("slowest tests:")
    for seconds, name in sorted(tests, reverse=True)[:5]:
        print(f"  {seconds:8.1f} s  {name}")
    print(f"tests: {len(tests) - failed} passed, {failed} failed")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]) if len(sys.argv) == 2 else 2)
