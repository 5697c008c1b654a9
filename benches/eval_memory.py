"""Memory of long `qphil eval` runs: peak resident set size against the task count.

    python3 benches/eval_memory.py [--qphil target/release/qphil] [--pairs 10000,50000,100000] [--env pointmaze-medium]

Runs `qphil eval --policy expert` over each number of random pairs (in process, 2 threads)
and reads each run's peak RSS from the kernel (`wait4`'s ru_maxrss); the growth per 10,000
tasks is the slope between consecutive sizes. Each run also rewrites its partial
results.json while it goes (every 1% of its tasks, at most once a second).
"""

import argparse
import json
import os
import subprocess
import tempfile
import time


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--qphil", default="target/release/qphil")
    p.add_argument("--pairs", default="10000,50000,100000")
    p.add_argument("--env", default="pointmaze-medium")
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args()
    rows = []
    for n in [int(x) for x in a.pairs.split(",")]:
        out = os.path.join(tempfile.mkdtemp(), "results.json")
        cmd = [a.qphil, "eval", "--policy", "expert", "--env", a.env, "--pairs", str(n), "--jobs", str(a.jobs), "--out", out]
        t0 = time.time()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _, code, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(code)
        assert proc.returncode == 0, f"qphil eval exited {proc.returncode}"
        report = json.load(open(out))
        assert report["complete"] and len(report["episodes"]) == n
        rows.append({
            "tasks": n,
            "wall_s": round(time.time() - t0, 2),
            "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
            "results_file_mib": round(os.path.getsize(out) / 2**20, 1),
        })
    slopes = [
        round((b["peak_rss_mib"] - a_["peak_rss_mib"]) / ((b["tasks"] - a_["tasks"]) / 10000), 2)
        for a_, b in zip(rows, rows[1:])
    ]
    print(json.dumps({"env": a.env, "runs": rows, "peak_rss_growth_per_10000_tasks_mib": slopes}, indent=2))


if __name__ == "__main__":
    main()
