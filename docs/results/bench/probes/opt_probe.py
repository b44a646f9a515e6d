import time, jax, jax.numpy as jnp, numpy as np
from benchmarks.timing import interleaved
from hrjax import xla_options
base = xla_options.compiler_options()
def conv(x, w): return jax.lax.conv_general_dilated(x, w, (1,1), ((1,1),(1,1)), dimension_numbers=("NHWC","HWIO","NHWC"))
def run(x, w, dy):
    y, vjp = jax.vjp(conv, x, w); return (y, *vjp(dy))
variants = {"hrjax": {}, "onednn": {"xla_cpu_use_onednn": True},
            "onednn_fusion": {"xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"},
            "ynn_conv": {"xla_cpu_experimental_ynn_fusion_type": base.get("xla_cpu_experimental_ynn_fusion_type","")+",LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"},
            "xnn_conv": {"xla_cpu_experimental_xnn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"}}
rng = np.random.default_rng(0)
for shape, co in [((8,64,192,4),4), ((8,32,96,24),8), ((8,64,192,4),1), ((8,16,48,16),16)]:
    x = rng.standard_normal(shape, np.float32); w = rng.standard_normal((3,3,shape[-1],co), np.float32)
    dy = rng.standard_normal(shape[:-1]+(co,), np.float32)
    fns, names = [], []
    for n, o in variants.items():
        try:
            f = jax.jit(run, compiler_options={**base, **o}); jax.block_until_ready(f(x,w,dy)); fns.append(lambda f=f: f(x,w,dy)); names.append(n)
            ref = run(x,w,dy); got = f(x,w,dy)
            err = max(float(jnp.max(jnp.abs(a-b))) for a,b in zip(ref,got))
        except Exception as e:
            print(n, "rejected", str(e)[:100]); continue
    ms = [t.median_ms for t in interleaved(fns, warmup=1, repeats=7)]
    print(shape, co, {n: round(m,2) for n, m in zip(names, ms)}, flush=True)
