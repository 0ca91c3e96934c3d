"""Shared test helpers: fake models and sources, dataset-folder writers, reference paths."""
