"""Training metrics to disk: JSON lines and TensorBoard events, from process 0 only."""

from __future__ import annotations

import json

import jax
from tensorboardX import SummaryWriter

from o2a_jax.checkpoint import WorkDir


class MetricWriter:
    """JSON lines (`metrics.jsonl`) and TensorBoard events (`tb/`), written by process 0 only."""

    def __init__(self, files: WorkDir):
        self._active = jax.process_index() == 0
        if self._active:
            self._jsonl = open(files.metrics, "a", encoding="utf-8")  # noqa: SIM115
            self._tb = SummaryWriter(str(files.tensorboard))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self._active:
            return
        self._jsonl.write(json.dumps({"step": step, **metrics}) + "\n")
        self._jsonl.flush()
        for name, value in metrics.items():
            self._tb.add_scalar(f"train/{name}", value, step)
        self._tb.flush()

    def close(self) -> None:
        if self._active:
            self._jsonl.close()
            self._tb.close()
