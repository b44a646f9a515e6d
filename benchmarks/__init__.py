"""Micro-benchmarks of hrjax against PyTorch and of its kernels, and the GPU check; run from the
repository root as modules, ``python -m benchmarks.bench_warp --help``. Not installed with hrjax.

``timing``: the one interleaved timer and the machine line every benchmark prints; ``common``:
the machine's peaks, cost counts, result rows and tables; ``train_steps`` / ``torch_reference``:
the train steps compared (PyTorch is optional). The studies that write docs/results are in
``experiments/``.
"""
