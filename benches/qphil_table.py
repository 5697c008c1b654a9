"""Markdown table of benches/qphil_results.sh output (JSON lines on stdin or in files):
success mean +- std over seeds per maze and augmentation, with the failure breakdown."""
import json, statistics, sys, collections

rows = [json.loads(l) for f in (sys.argv[1:] or ["-"]) for l in (sys.stdin if f == "-" else open(f)) if l.strip().startswith("{")]
groups = collections.OrderedDict()
for r in rows:
    groups.setdefault((r["maze"], r["augmentation"]), []).append(r)
print("| maze | augmentation | seeds | success % (mean +- std) | per seed | with constrained plans | plan validity | plans reaching goal | landmark reaching | failures: bad plan / on the way / final approach | train s (mean) |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for (m, a), rs in groups.items():
    sc = [100 * r["success"] for r in rs]
    sd = statistics.stdev(sc) if len(sc) > 1 else 0.0
    cc = [100 * r["success_constrained"] for r in rs]
    csd = statistics.stdev(cc) if len(cc) > 1 else 0.0
    d = lambda k: statistics.mean(r["diagnostics"][k] for r in rs)
    f = lambda k: sum(r["diagnostics"][k] for r in rs)
    print(f"| {m} | {a} | {len(rs)} | {statistics.mean(sc):.1f} +- {sd:.1f} | {' / '.join(f'{v:.1f}' for v in sc)} | {statistics.mean(cc):.1f} +- {csd:.1f} | {100*d('plan_validity'):.1f}% | {100*d('plans_reaching_goal'):.1f}% | {100*d('landmark_reaching'):.1f}% | {f('failures_with_a_bad_plan')} / {f('failures_on_the_way')} / {f('failures_in_goal_landmark')} | {statistics.mean(r['train_s'] for r in rs):.0f} |")
