"""Small stand-ins shared by the train tests: a conv + BatchNorm model, its loss, a data source."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hrjax.train.step import example_keys


class TinyNet(nnx.Module):
    """conv (no bias) -> BatchNorm -> relu -> conv -> scale: every BatchNorm path of the step."""

    def __init__(self, *, axis_name: str | None = "data", seed: int = 0):
        rngs = nnx.Rngs(seed)
        self.conv = nnx.Conv(3, 4, (3, 3), use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(4, momentum=0.9, epsilon=1e-5, axis_name=axis_name, rngs=rngs)
        self.head = nnx.Conv(4, 2, (3, 3), rngs=rngs)
        self.scale = nnx.Param(jnp.asarray(0.5, jnp.float32))

    def __call__(self, x):
        return self.head(jax.nn.relu(self.bn(self.conv(x)))) * self.scale


def tiny_loss(model, batch, key, step):
    """Mean squared error with a random per-example weight drawn from ``example_keys``."""
    prediction = model(batch["target"])
    errors = jnp.mean((prediction - batch["reference"][..., :2]) ** 2, axis=(1, 2, 3))
    weights = jax.vmap(lambda k: jax.random.uniform(k, (), minval=0.5, maxval=1.5))(example_keys(key, batch))
    loss = jnp.mean(weights * errors)
    return loss, {"mse": jnp.mean(errors)}


class RandomPairs:
    """A pair source of deterministic random images: example i is a function of i alone."""

    def __init__(self, size: int = 64, height: int = 8, width: int = 8, poison: set[int] | None = None,
                 exception: type[BaseException] = RuntimeError):
        self.size, self.height, self.width = size, height, width
        self.poison = set(poison or ())
        self.exception = exception

    def __len__(self) -> int:
        return self.size

    def load(self, index: int, flip: bool = False) -> dict[str, np.ndarray]:
        if index in self.poison:
            raise self.exception(f"poisoned example {index}")
        rng = np.random.default_rng(index)
        target = rng.uniform(0, 1, (self.height, self.width, 3)).astype(np.float32)
        reference = rng.uniform(0, 1, (self.height, self.width, 3)).astype(np.float32)
        if flip:
            target, reference = target[:, ::-1].copy(), reference[:, ::-1].copy()
        K = np.array([[self.width, 0, self.width / 2], [0, self.width, self.height / 2], [0, 0, 1]], np.float32)
        return {"target": target, "reference": reference, "K": K}


@contextlib.contextmanager
def compiled_programs():
    """The names of the programs XLA compiles inside the block (JAX's monitoring events)."""
    names = []

    def on_event(event, duration, fun_name=None, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(fun_name)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
