"""The tuned rows of RESULTS.md's sweep section from benches/sweep.sh's JSON lines (files or
stdin): per maze and agent, each variant run with several seeds (SEED=S), success on the
table's pairs (eval seed = S) as mean +- std over seeds, and each seed's rate with its 95%
Wilson interval over the 1,000 pairs. usage: python3 benches/sweep_tuned.py OUT/*.jsonl
With --choose AGENT=VARIANT,... (e.g. qphil=ext*3,gcbc=lr*3) it prints instead one row per
maze, one column per chosen agent: mean +- std over the seeds of that variant."""
import json, math, statistics, sys


def wilson(p, n=1000, z=1.959964):
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


args = sys.argv[1:]
choose = None
if "--choose" in args:
    i = args.index("--choose")
    choose = [tuple(kv.split("=", 1)) for kv in args[i + 1].split(",")]
    del args[i : i + 2]
rows = [json.loads(l) for f in (args or ["-"]) for l in (sys.stdin if f == "-" else open(f)) if l.strip()]
groups = {}
for r in rows:
    groups.setdefault((r["maze"], r["agent"], r["variant"]), {})[r["seed"]] = r
if choose:
    mazes = [m for m in ("medium", "large", "ultra", "extreme") if any(k[0] == m for k in groups)]
    print("| maze | " + " | ".join(f"{a} ({v})" for a, v in choose) + " |")
    print("|---|" + "---|" * len(choose))
    for m in mazes:
        cells = []
        for a, v in choose:
            by = groups.get((m, a, v), {})
            p = [100 * by[s]["table_success"] for s in sorted(by)]
            cells.append(f"{statistics.mean(p):.1f} +- {statistics.stdev(p):.1f} ({len(p)})" if len(p) > 1 else
                         (f"{p[0]:.1f} (1)" if p else "-"))
        print(f"| {m} | " + " | ".join(cells) + " |")
    sys.exit(0)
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
