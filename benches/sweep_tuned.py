"""The tuned rows of RESULTS.md's sweep section from benches/sweep.sh's JSON lines (files or
stdin): per maze and agent, each variant run with several seeds (SEED=S), success on the
table's pairs (eval seed = S) as mean +- std over seeds, and each seed's rate with its 95%
Wilson interval over the 1,000 pairs. usage: python3 benches/sweep_tuned.py OUT/*.jsonl"""
import json, math, statistics, sys


def wilson(p, n=1000, z=1.959964):
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


rows = [json.loads(l) for f in (sys.argv[1:] or ["-"]) for l in (sys.stdin if f == "-" else open(f)) if l.strip()]
groups = {}
for r in rows:
    groups.setdefault((r["maze"], r["agent"], r["variant"]), {})[r["seed"]] = r
print("| maze | agent | variant | seeds | success % (mean +- std) | per seed (95% interval) | train s (mean) |")
print("|---|---|---|---|---|---|---|")
for (m, a, v), by in sorted(groups.items()):
    if len(by) < 2:
        continue
    rs = [by[s] for s in sorted(by)]
    p = [100 * r["table_success"] for r in rs]
    per = " / ".join(f"{x:.1f} ({100 * wilson(x / 100)[0]:.1f}-{100 * wilson(x / 100)[1]:.1f})" for x in p)
    print(f"| {m} | {a} | {v} | {len(rs)} | {statistics.mean(p):.1f} +- {statistics.stdev(p):.1f} | {per} | "
          f"{statistics.mean(r['train_s'] for r in rs):.0f} |")
