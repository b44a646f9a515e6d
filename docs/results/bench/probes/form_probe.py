import jax, jax.numpy as jnp, numpy as np
from benchmarks.timing import interleaved
from benchmarks.bench_conv_forms import taps_conv
from hrjax import xla_options
from hrjax.models.layers import patches_conv
P = ((1,1),(1,1))
def lax_conv(x, w, s, p): return jax.lax.conv_general_dilated(x, w, s, p, dimension_numbers=("NHWC","HWIO","NHWC"))
def elementwise_conv(x, w, s, p):
    kh, kw, c, o = w.shape
    x = jnp.pad(x, ((0,0),p[0],p[1],(0,0)))
    H, W = x.shape[1]-kh+1, x.shape[2]-kw+1
    y = 0.0
    for i in range(kh):
        for j in range(kw):
            win = x[:, i:i+H, j:j+W]
            for ci in range(c):
                y = y + win[..., ci:ci+1] * w[i, j, ci]
    return y
def mk(conv):
    def run(x, w, dy):
        y, vjp = jax.vjp(lambda x, w: conv(x, w, (1,1), P), x, w); return (y, *vjp(dy))
    return xla_options.jit(run)
rng = np.random.default_rng(0)
forms = {"lax": lax_conv, "taps": taps_conv, "patches": patches_conv, "elem": elementwise_conv}
for shape, co in [((8,64,192,4),4), ((8,64,192,4),1), ((8,32,96,8),1), ((8,32,96,24),8), ((8,32,96,8),4), ((8,16,48,16),16), ((8,16,48,32),16)]:
    x = rng.standard_normal(shape, np.float32); w = rng.standard_normal((3,3,shape[-1],co), np.float32)
    dy = rng.standard_normal(shape[:-1]+(co,), np.float32)
    fs = {n: mk(f) for n, f in forms.items() if not (n == "elem" and shape[-1]*co > 200)}
    ref = fs["lax"](x, w, dy)
    for n, f in fs.items():
        err = max(float(jnp.max(jnp.abs(a-b)/ (1+jnp.max(jnp.abs(b))))) for a,b in zip(f(x,w,dy), ref)); assert err < 1e-4, (n, err)
    ms = [t.median_ms for t in interleaved([lambda f=f: f(x,w,dy) for f in fs.values()], warmup=1, repeats=7)]
    print(shape, co, {n: round(m,2) for n, m in zip(fs, ms)}, flush=True)
