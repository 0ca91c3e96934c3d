"""Evaluate a One2Any checkpoint (see `o2a_jax.cli.evaluate` for the flags; `--help`).

With no arguments it evaluates ./workdir/tiny on the held-out synthetic objects.
"""

from o2a_jax.cli.evaluate import entry_point, main, parse_args

__all__ = ["entry_point", "main", "parse_args"]

if __name__ == "__main__":
    entry_point()
