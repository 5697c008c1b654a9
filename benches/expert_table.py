#!/usr/bin/env python3
"""Summarises `qphil eval --policy expert ... --out X.json` files into a Markdown table:
success rate (Wilson 95% interval), median / 95th percentile / max steps of the successes."""
import json, sys

print("| env | episodes | success | 95% interval | median steps | p95 steps | max steps |")
print("|---|---|---|---|---|---|---|")
for path in sys.argv[1:]:
    d = json.load(open(path))
    steps = sorted(e["steps"] for e in d["episodes"] if e["success"])
    p95 = steps[min(len(steps) - 1, int(0.95 * len(steps)))] if steps else "-"
    print(f"| {d['env']} | {len(d['episodes'])} | {100 * d['success_rate']:.1f}% | {100 * d['success_ci95'][0]:.1f}-{100 * d['success_ci95'][1]:.1f} "
          f"| {d['median_steps_success']} | {p95} | {steps[-1] if steps else '-'} |")
