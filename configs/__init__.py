"""Experiment configurations: each module exposes get_config()."""
