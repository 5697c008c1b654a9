"""Summarises benches/baselines_table.sh's JSON lines (stdin or files) as RESULTS.md's table:
per maze and agent, success mean +- std over seeds, each seed's rate and 95% interval, mean
training seconds. usage: python3 benches/baselines_table.py OUT/*.jsonl"""
import json, statistics, sys

rows = [json.loads(l) for f in (sys.argv[1:] or ["-"]) for l in (sys.stdin if f == "-" else open(f)) if l.strip()]
mazes = ["medium", "large", "ultra", "extreme"]
agents = ["hiql", "hiql-norep", "gcivl", "gciql", "gcbc"]
print("| maze | agent | seeds | success % (mean +- std) | per seed (95% interval) | train s (mean) |")
print("|---|---|---|---|---|---|")
for m in mazes:
    for a in agents:
        r = sorted((x for x in rows if x["maze"] == m and x["agent"] == a), key=lambda x: x["seed"])
        if not r:
            continue
        s = [100 * x["success"] for x in r]
        sd = statistics.stdev(s) if len(s) > 1 else float("nan")
        per = " / ".join(f"{100 * x['success']:.1f} ({100 * x['ci95'][0]:.1f}-{100 * x['ci95'][1]:.1f})" for x in r)
        print(f"| {m} | {a} | {len(r)} | {statistics.mean(s):.1f} +- {sd:.1f} | {per} | {statistics.mean(x['train_s'] for x in r):.0f} |")
