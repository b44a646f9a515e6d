"""Choosing between a C++ kernel and its pure-JAX twin, once, for every op that has both.

An op with a kernel says only which XLA function, which kernel and which static arguments:
``on_cpu(kernel, xla)`` runs ``kernel`` where the program lowers for CPU and ``xla`` elsewhere
(``jax.lax.platform_dependent``, so a jitted function still lowers for GPU and TPU), and
``custom_vjp_op`` gives a forward and a backward chosen that way one custom VJP whose
residuals are the primal inputs.
"""

from __future__ import annotations

from collections.abc import Callable

import jax


def on_cpu(kernel: Callable, xla: Callable, use_kernels: bool = True) -> Callable:
    """``kernel(*args)`` where this lowers for CPU, ``xla(*args)`` elsewhere; ``xla`` everywhere
    when not ``use_kernels`` (``hrjax.kernels.use_cpu_kernels`` decides that at trace time)."""
    if not use_kernels:
        return xla

    def call(*args):
        return jax.lax.platform_dependent(*args, cpu=kernel, default=xla)

    return call


def custom_vjp_op(forward_kernel: Callable, forward_xla: Callable, backward_kernel: Callable,
                  backward_xla: Callable, use_kernels: bool = True) -> Callable:
    """A function with a custom VJP: ``forward(*primals)`` and
    ``backward(*primals, cotangent) -> one cotangent per primal``, each through ``on_cpu``.

    ``cotangent`` has the structure of the forward's output. The primals are the residuals:
    the ops here recompute what they need from them rather than keep intermediates.
    """
    forward = on_cpu(forward_kernel, forward_xla, use_kernels)
    backward = on_cpu(backward_kernel, backward_xla, use_kernels)

    @jax.custom_vjp
    def op(*primals):
        return forward(*primals)

    def op_fwd(*primals):
        return forward(*primals), primals

    def op_bwd(primals, cotangent):
        return tuple(backward(*primals, cotangent))

    op.defvjp(op_fwd, op_bwd)
    return op
