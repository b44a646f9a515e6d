"""Count the lowered step's StableHLO operations by the name stack of each (a probe).

    PYTHONPATH=. JAX_PLATFORMS=cpu python docs/results/bench/probes/ops_by_scope.py [demo_default|demo]
"""
import collections, re, sys
from benchmarks.bench_train_step import NAMED_ROWS
from benchmarks.train_steps import HrjaxStep

config, m, aug, h, w = NAMED_ROWS[sys.argv[1] if len(sys.argv) > 1 else "demo_default"]
hr = HrjaxStep(m, aug, h, w, config=config)
lowered = hr.step.trace(hr.state, hr.batch).lower()
text = lowered.as_text(debug_info=True)
# location aliases: #locN = loc("name"(...))
aliases = dict(re.findall(r'^(#loc\d+) = loc\((.*)\)$', text, re.M))
def resolve(ref, depth=0):
    body = aliases.get(ref, ref)
    m_ = re.match(r'"([^"]*)"', body)
    if m_:
        return m_.group(1)
    refs = re.findall(r'#loc\d+', body)
    for r in refs:
        if depth < 8:
            got = resolve(r, depth + 1)
            if got:
                return got
    return ""
counts = collections.Counter(); convs = collections.Counter()
for line in text.splitlines():
    if "stablehlo." not in line or line.startswith("#loc"):
        continue
    loc = re.search(r'loc\((#loc\d+|"[^"]*"[^)]*)\)\s*$', line)
    name = resolve(loc.group(1)) if loc else ""  # a quoted location resolves to its own name
    parts = [p for p in name.split("/") if p]
    # three levels of the name stack; five inside the step's finite-gradient cond (the optimiser)
    key = "/".join(parts[:5] if "branch_1_fun" in name or name.endswith("/cond") else parts[:3])
    counts[key] += 1
    if "convolution" in line:
        convs[key] += 1
total = sum(counts.values())
print("total ops", total)
for k, v in counts.most_common(40):
    print(f"{v:6d} {convs[k]:4d}  {k}")
