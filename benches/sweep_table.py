"""Summarises benches/sweep.sh's JSON lines (files or stdin) as RESULTS.md's sweep table: per
agent, each variant's success on the validation pairs (with its 95% interval) and on the
table's pairs, and the variant the validation pairs choose (the best; marked when it is
inside the default's 95% interval). usage: python3 benches/sweep_table.py OUT/*.jsonl"""
import json, sys

rows = [json.loads(l) for f in (sys.argv[1:] or ["-"]) for l in (sys.stdin if f == "-" else open(f)) if l.strip()]
agents = ["qphil", "hiql", "hiql-norep", "gcivl", "gciql", "gcbc"]
variants = ["default", "lr/3", "lr*3", "lr*10", "ext/3", "ext*3"]
# One table per maze and training seed that has a sweep (a default beside other variants).
for maze, seed in sorted({(r["maze"], r["seed"]) for r in rows}):
    mine = [r for r in rows if r["maze"] == maze and r["seed"] == seed]
    if not any(r["variant"] == "default" for r in mine) or len({r["variant"] for r in mine}) < 2:
        continue
    print(f"{maze}, training seed {seed}: validation success % (95% interval) / success on the table's pairs")
    print("| agent | " + " | ".join(variants) + " | chosen |")
    print("|---|" + "---|" * len(variants) + "---|")
    for a in agents:
        by = {r["variant"]: r for r in mine if r["agent"] == a}
        if not by:
            continue
        cells = []
        for v in variants:
            r = by.get(v)
            if r is None:
                cells.append("-")
                continue
            lo, hi = r["val_ci95"]
            cells.append(f"{100 * r['val_success']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) / {100 * r['table_success']:.1f}")
        best = max(by.values(), key=lambda r: r["val_success"])
        default = by.get("default")
        chosen = best["variant"]
        note = ""
        if chosen != "default" and default is not None and best["val_success"] <= default["val_ci95"][1]:
            note = ", inside the default's interval"
        settings = best["settings"].replace("\n", "; ") if chosen != "default" else ""
        print(f"| {a} | " + " | ".join(cells) + f" | {chosen}{' (' + settings + note + ')' if settings else ''} |")
    print()
