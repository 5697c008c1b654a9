"""Memory of one long `qphil eval`: resident set size against tasks done, from the partial
results.json the run rewrites every 1% of its tasks.

    python3 benches/eval_memory.py [--qphil target/release/qphil] [--pairs 100000] [--env pointmaze-medium]

Samples /proc/PID/status (VmRSS, VmHWM) every 0.2 s and counts the episodes of the partial
results file; prints the RSS at each 10,000 tasks, its growth per 10,000 tasks and the peak.
"""

import argparse
import json
import os
import subprocess
import tempfile
import time


def status(pid):
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) / 1024.0  # MiB
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--qphil", default="target/release/qphil")
    p.add_argument("--pairs", type=int, default=100000)
    p.add_argument("--env", default="pointmaze-medium")
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args()
    out = os.path.join(tempfile.mkdtemp(), "results.json")
    cmd = [a.qphil, "eval", "--policy", "expert", "--env", a.env, "--pairs", str(a.pairs), "--jobs", str(a.jobs), "--out", out]
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples, peak = [], 0.0
    while proc.poll() is None:
        try:
            s = status(proc.pid)
            with open(out, "rb") as f:
                done = f.read().count(b'"task_id"')
        except (FileNotFoundError, ProcessLookupError):
            time.sleep(0.2)
            continue
        peak = max(peak, s.get("VmHWM", 0.0))
        samples.append((done, s.get("VmRSS", 0.0)))
        time.sleep(0.2)
    wall = time.time() - t0
    assert proc.returncode == 0, f"qphil eval exited {proc.returncode}"
    final = json.load(open(out))
    rows = []
    for k in range(1, a.pairs // 10000 + 1):
        at = [rss for done, rss in samples if done >= 10000 * k]
        if at:
            rows.append({"tasks": 10000 * k, "rss_mib": round(at[0], 1)})
    growth = [round(b["rss_mib"] - a_["rss_mib"], 2) for a_, b in zip(rows, rows[1:])]
    print(json.dumps({
        "command": " ".join(cmd[:-1] + ["OUT"]),
        "episodes": len(final["episodes"]),
        "complete": final["complete"],
        "wall_s": round(wall, 1),
        "results_file_mib": round(os.path.getsize(out) / 2**20, 1),
        "peak_rss_mib": round(peak, 1),
        "rss_at": rows,
        "growth_per_10000_tasks_mib": growth,
    }, indent=2))


if __name__ == "__main__":
    main()
