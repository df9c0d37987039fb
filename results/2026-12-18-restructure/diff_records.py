"""Diff per-episode benchmark records, leaving out wall-clock fields (planning times, setup
time, and in continuous episodes the makespan and m^2/s, which include planning time)."""
import json, sys
TIMED = {"planning_ms_median", "planning_ms_p95", "setup_ms", "planning_ms", "makespan_s", "m2_per_s"}
def load(paths):
    recs = []
    for p in paths:
        recs += json.load(open(p))["episodes"]
    return {(r["map"], r["planner"]): {k: v for k, v in r.items() if k not in TIMED} for r in recs}
a = load(sys.argv[1].split(",")); b = load(sys.argv[2].split(","))
keys = sorted(set(a) & set(b))
diffs = [(k, a[k], b[k]) for k in keys if a[k] != b[k]]
print(f"{len(keys)} (map, planner) records compared, {len(set(a) ^ set(b))} only on one side, {len(diffs)} differ")
for k, x, y in diffs[:20]:
    print(k, {f: (x.get(f), y.get(f)) for f in set(x) | set(y) if x.get(f) != y.get(f)})
