"""Train One2Any (see `o2a_jax.cli.train` for the flags; `python train.py --help`).

With no arguments it trains configs/tiny on the embedded synthetic pairs into ./workdir/tiny.
"""

from o2a_jax.cli.train import entry_point, main

__all__ = ["entry_point", "main"]

if __name__ == "__main__":
    entry_point()
