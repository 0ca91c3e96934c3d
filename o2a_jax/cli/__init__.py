"""Command lines: `train` (train.py, o2a-train) and `evaluate` (eval.py, o2a-eval).

The other commands live beside their code: `o2a_jax.inference.predict` (o2a-predict),
`o2a_jax.convert` (o2a-convert), `o2a_jax.data.shards_cli` (o2a-shards), `o2a_jax.compare`
(o2a-compare). Each module's `entry_point()` is its `[project.scripts]` entry point.
"""
