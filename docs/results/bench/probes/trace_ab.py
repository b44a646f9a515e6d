import os, time, re
from benchmarks.train_steps import HrjaxStep
for rnd in range(2):
    for v in ("1", "0"):
        os.environ["HRJAX_CONV_PATCHES"] = v
        hr = HrjaxStep(2, True, 64, 192, config="cpu_tiny")
        t = time.perf_counter(); tr = hr.step.trace(hr.state, hr.batch); t1 = time.perf_counter() - t
        t = time.perf_counter(); lo = tr.lower(); t2 = time.perf_counter() - t
        n = len(re.findall(r"= stablehlo\.|stablehlo\.\w+\s*\(", lo.as_text()))
        print(f"round {rnd} patches={v}: trace {t1:.1f} s, lower {t2:.1f} s, {n} StableHLO ops", flush=True)
