"""The studies that write docs/results: rows (configs) x seeds trained with held-out evaluation
(``study``, ``ablation``, ``ablation_levels``, ``stability``, ``lr_schedule``), the repeated demo
(``demo_repeat``) and the kill -9 soak (``soak_kills``). Run from the repository root as modules,
``python -m experiments.ablation --help``. Not installed with hrjax.
"""
