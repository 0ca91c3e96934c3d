"""Command lines over several packages: `train` (train.py, o2a-train), `evaluate` (eval.py,
o2a-eval) and `shards` (o2a-shards: data's shard files, and their query latents from
inference's VAE encoder).

The other commands live beside their code: `o2a_jax.inference.predict` (o2a-predict),
`o2a_jax.convert` (o2a-convert), `o2a_jax.compare` (o2a-compare). All follow
`o2a_jax.command`: `main(argv) -> int`, `entry_point()` for `[project.scripts]`, one error line
and exit status 2 on bad input.
"""
