#!/usr/bin/env python3
"""Summarises benches/sim_vs_mujoco.sh output: per config the median (min-max) env steps/s over
rounds and the ratio to the MuJoCo C loop and the OGBench env of the same round."""
import json, statistics as st, sys
rows=[json.loads(l) for l in open(sys.argv[1]) if l.strip()]
rounds=[]; cur={}
for d in rows:
    if 'env' in d: cur[(d['env'],d['physics'],d['envs'],d['solver_iterations'],d['merge_walls'])]=d
    elif 'mujoco' in d:
        for m,k in [('medium','AntMaze_Medium-v5'),('large','AntMaze_Large-v5')]:
            cur['c_'+m]=d[k]['c_loop_env_steps_per_s']; cur['g_'+m]=d[k]['env_steps_per_s']
    elif 'ogbench' in d:
        for m in ['medium','large']: cur['o_'+m]=d[f'antmaze-{m}-navigate-v0']['env_steps_per_s']
        rounds.append(cur); cur={}
print(len(rounds),'rounds')
for m in ['medium','large']:
    print(f"peers {m}: C loop {[round(r['c_'+m]) for r in rounds]}, Gymnasium-Robotics env {[round(r['g_'+m]) for r in rounds]}, OGBench env {[round(r['o_'+m]) for r in rounds]}")
    for key in rounds[0]:
        if isinstance(key,str) or key[0]!='antmaze-'+m and key[0]!='pointmaze-'+m: continue
        ours=[r[key]['env_steps_per_s'] for r in rounds]
        line=f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {key[4]} | {st.median(ours):.0f} ({min(ours):.0f}-{max(ours):.0f})"
        if key[0].startswith('ant'):
            rc=[r[key]['env_steps_per_s']/r['c_'+m] for r in rounds]; ro=[r[key]['env_steps_per_s']/r['o_'+m] for r in rounds]
            line+=f" | {st.median(rc):.2f} ({min(rc):.2f}-{max(rc):.2f}) | {st.median(ro):.2f} ({min(ro):.2f}-{max(ro):.2f}) |"
        print(line)
