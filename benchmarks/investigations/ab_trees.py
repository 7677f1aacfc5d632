"""Seconds per registration of two code trees in one run: a worker process per tree, pairs alternating.

    python benchmarks/investigations/ab_trees.py PAIRS.csv PRESET TREE_A/src TREE_B/src REPEATS

Each worker imports bufferx from its tree (PYTHONPATH), loads every pair's clouds once and registers on
request; the pairs run in turn, A before B on even (pair + repeat), B before A on odd, after one warm-up
call each. Prints each pair's medians and the median over pairs of each tree and of the per-pair ratio B / A.
A tree is a checkout or a `git worktree add DIR REV` of another commit.
"""
import json
import os
import statistics
import subprocess
import sys
WORKER = r'''
import sys, json, time
import bufferx
from bufferx.datasets import PairsCsv, load_cloud
ds = PairsCsv(sys.argv[1]); preset = sys.argv[2]
pairs = [ds[i] for i in range(len(ds))]
clouds = {}
for line in sys.stdin:
    i = int(line)
    if i not in clouds: clouds[i] = (load_cloud(pairs[i].source), load_cloud(pairs[i].target))
    s, t = clouds[i]
    t0 = time.perf_counter(); r = bufferx.register(s, t, preset=preset); dt = time.perf_counter() - t0
    print(json.dumps(dict(i=i, s=dt, case=pairs[i].case_id, conf=r.confidence)), flush=True)
'''
csv, preset, a, b, reps = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
def start(tree):
    env = dict(os.environ, PYTHONPATH=tree)
    return subprocess.Popen([sys.executable, '-c', WORKER, csv, preset], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
W = {'A': start(a), 'B': start(b)}
n = sum(1 for _ in open(csv)) - 1
times = {'A': {}, 'B': {}}
def run(k, i):
    W[k].stdin.write(f"{i}\n"); W[k].stdin.flush(); r = json.loads(W[k].stdout.readline()); times[k].setdefault(i, []).append(r['s']); return r
run('A', 0)  # warm-up: the first call loads the networks and compiles the kernels
run('B', 0)
times = {'A': {}, 'B': {}}
for rep in range(reps):
    for i in range(n):
        order = ('A', 'B') if (i + rep) % 2 == 0 else ('B', 'A')
        for k in order: r = run(k, i)
        print(r['case'][:36], ' '.join(f"{k} {statistics.median(times[k][i]):.2f}" for k in 'AB'), flush=True)
ma = statistics.median([statistics.median(v) for v in times['A'].values()]); mb = statistics.median([statistics.median(v) for v in times['B'].values()])
ratios = [statistics.median(times['B'][i]) / statistics.median(times['A'][i]) for i in times['A']]
print(f"median of per-pair medians: A {ma:.3f} s, B {mb:.3f} s, B/A {mb/ma:.3f}; median per-pair ratio {statistics.median(ratios):.3f}")
for w in W.values(): w.stdin.close()
