import jax, jax.numpy as jnp, numpy as np
from benchmarks.timing import interleaved
from hrjax import xla_options
from hrjax.models.layers import space_to_depth_conv, patches_conv
P = ((3,3),(3,3))
def lax_conv(x, w): return jax.lax.conv_general_dilated(x, w, (2,2), P, dimension_numbers=("NHWC","HWIO","NHWC"))
def s2d(x, w): return space_to_depth_conv(x, w, P)
def pat(x, w): return patches_conv(x, w, (2,2), P)
rng = np.random.default_rng(0)
for shape, co in [((8,128,416,3),64), ((8,128,416,6),64), ((8,64,192,3),16)]:
    x = rng.standard_normal(shape, np.float32); w = rng.standard_normal((7,7,shape[-1],co), np.float32)
    dy = rng.standard_normal(lax_conv(x, w).shape, np.float32)
    fns, names = [], []
    for n, f in [("lax", lax_conv), ("s2d", s2d), ]:
        fwd = xla_options.jit(f)
        dw = xla_options.jit(lambda x, w, dy, f=f: jax.vjp(lambda w: f(x, w), w)[1](dy)[0])
        np.testing.assert_allclose(fwd(x, w), lax_conv(x, w), rtol=1e-3, atol=1e-3)
        fns += [lambda fwd=fwd: fwd(x, w), lambda dw=dw: dw(x, w, dy)]; names += [n + ".fwd", n + ".dw"]
    ms = [t.median_ms for t in interleaved(fns, warmup=1, repeats=7)]
    print(shape, co, {n: round(m,2) for n, m in zip(names, ms)}, flush=True)
