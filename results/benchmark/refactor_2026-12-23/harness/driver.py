"""Old and new code timed in alternating rounds on one host: two persistent worker processes (worker.py), the old
one on PYTHONPATH=/tmp/oldshim (nsactor.{envs,modules,agents} linked to a worktree of the old commit), the new one
on the installed package; per round each times the train step (3 calls), the ablation's step (3) and batch-1
inference (8), the order of the two sides alternating. ``python driver.py ROUNDS`` (writes result.json)."""
import json
import os
import statistics as st
import subprocess
import sys
from pathlib import Path

rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 6
py = "/work/main/.venv/bin/python"
env_old = dict(os.environ, PYTHONPATH="/tmp/oldshim")
env_new = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
procs = {}
for side, env in (("old", env_old), ("new", env_new)):
    p = subprocess.Popen([py, str(Path(__file__).with_name("worker.py"))], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env, cwd="/tmp")
    procs[side] = p
    print(side, p.stdout.readline().strip(), flush=True)
plan = [("train", 3), ("none", 3), ("infer", 8)]
res = {s: {n: [] for n, _ in plan} for s in procs}
for r in range(rounds):
    order = ("old", "new") if r % 2 == 0 else ("new", "old")
    for name, n in plan:
        for side in order:
            procs[side].stdin.write(f"{name} {n}\n")
            procs[side].stdin.flush()
            out = json.loads(procs[side].stdout.readline())
            res[side][name].append(st.median(out["ms"]))
    print(r, {s: {n: round(v[-1], 1) for n, v in res[s].items()} for s in res}, flush=True)
summary = {}
for name, _ in plan:
    o, n = res["old"][name], res["new"][name]
    summary[name] = {"old_ms": round(st.median(o), 2), "new_ms": round(st.median(n), 2),
                     "ratio_median_paired": round(st.median([b / a for a, b in zip(o, n, strict=True)]), 4),
                     "ratio_of_medians": round(st.median(n) / st.median(o), 4), "rounds": rounds}
print(json.dumps(summary, indent=1))
json.dump({"rounds_ms": res, "summary": summary}, open("result.json", "w"), indent=1)
for p in procs.values():
    p.stdin.close()
    p.wait()
