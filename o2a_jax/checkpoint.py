"""A training run's files: its work directory and the Orbax checkpoints in it (state,
data-iterator state and config).

The one owner of the on-disk layout of a run: `WorkDir` names the work directory's files
(training writes them, evaluation and inference read them through `checkpoints_dir`,
`restore_variables` and the names below). The checkpoints are in `<workdir>/checkpoints/`
(`CHECKPOINTS_DIR`), one folder per step, each holding three items:

* `state`: one PyTree `{"train": TrainState, "rng": base key}` (`run_tree`: params,
  batch_stats, opt_state, step, skip counters; the base PRNG key as raw uint32 key data);
* `data`: JSON `{"process_count": P, "processes": [state of process 0, ..., P-1]}`; each
  process's loader state is gathered to process 0, which writes the item;
* `config`: the resolved experiment config as JSON.

Saves are asynchronous (`wait()` before exit). Restores read into an abstract state (structs
with the *current* mesh's shardings), so a run saved on 8 devices restores on 4. Failures raise;
nothing here ever falls back to a fresh initialisation. `restore_variables` reads only the
model variables of a step (for evaluation and inference, on any device count).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from orbax.checkpoint.checkpoint_managers import preservation_policy

log = logging.getLogger(__name__)

STATE, DATA, CONFIG = "state", "data", "config"
TRAIN, RNG = "train", "rng"

CONFIG_FILE = "config.json"
CHECKPOINTS_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"


@dataclass(frozen=True)
class WorkDir:
    """The files of one training run under `root`.

    config.json (the resolved ExperimentConfig), checkpoints/ (`Checkpointer`), metrics.jsonl
    (one JSON object per logged step), tb/ (TensorBoard events), profile/ (jax.profiler traces),
    jax_cache/ (the persistent compilation cache unless `train.compile_cache_dir` is set).
    """

    root: Path

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS_DIR

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_FILE

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def profile(self) -> Path:
        return self.root / "profile"

    @property
    def compile_cache(self) -> Path:
        return self.root / "jax_cache"


def run_tree(train_state: Any, rng: Any) -> dict[str, Any]:
    """The `state` item's PyTree: `{"train": train_state, "rng": rng}` (arrays or structs)."""
    return {TRAIN: train_state, RNG: rng}


class CheckpointError(RuntimeError):
    """A checkpoint could not be found or restored as requested."""


def _gather_json(obj: Any) -> list[Any]:
    """Every process's JSON-able `obj`, in process order (a collective: all processes call)."""
    if jax.process_count() == 1:
        return [obj]
    raw = np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8)
    sizes = multihost_utils.process_allgather(np.asarray([raw.size], np.int32))
    padded = np.zeros(int(np.max(sizes)), np.uint8)
    padded[: raw.size] = raw
    rows = multihost_utils.process_allgather(padded)
    return [
        json.loads(bytes(r[: int(n)]).decode()) for r, n in zip(rows, sizes.ravel(), strict=True)
    ]


class Checkpointer:
    """CheckpointManager over `directory` with the run's three items.

    Args:
      directory: the run's checkpoint folder (created if missing).
      max_to_keep: newest checkpoints kept.
      keep_steps: steps never deleted besides those (a run's kept epochs; a resumed run
        passes them again, so they survive its saves too).
      async_save: write in a background thread (blocking only while arrays are copied).
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        max_to_keep: int,
        keep_steps: tuple[int, ...] = (),
        async_save: bool = True,
    ):
        self.directory = Path(directory).absolute()
        policy = preservation_policy.AnyPreservationPolicy(
            [preservation_policy.LatestN(max_to_keep), preservation_policy.CustomSteps(keep_steps)]
        )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, enable_async_checkpointing=async_save, create=True
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=(STATE, DATA, CONFIG)
        )

    def latest_step(self) -> int | None:
        """Newest complete step, or None (interrupted `*.orbax-checkpoint-tmp` saves ignored)."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state: Any, data_state: Any, config: dict) -> None:
        """Save (collective: every process calls it with its own `data_state`)."""
        processes = _gather_json(data_state)
        data = {"process_count": len(processes), "processes": processes}
        self._manager.save(
            step,
            args=ocp.args.Composite(
                **{
                    STATE: ocp.args.StandardSave(state),
                    DATA: ocp.args.JsonSave(data),
                    CONFIG: ocp.args.JsonSave(config),
                }
            ),
            force=True,
        )

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, Any, dict]:
        """Restore `(state, this process's data state, config)` at `step` (default: latest).

        Args:
          abstract_state: the state PyTree as jax.ShapeDtypeStruct leaves carrying the target
            shardings (from `jax.eval_shape` and the current mesh).
        Raises:
          CheckpointError if there is no checkpoint, a leaf of `abstract_state` is missing from
          it or saved with another shape (checked on the saved metadata before any array is
          read), or the saved data state was written by a different number of processes.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint under {self.directory}")
        _check_saved_shapes(self.directory / str(step) / STATE, abstract_state)
        out = self._manager.restore(
            step,
            args=ocp.args.Composite(
                **{
                    STATE: ocp.args.StandardRestore(abstract_state),
                    DATA: ocp.args.JsonRestore(),
                    CONFIG: ocp.args.JsonRestore(),
                }
            ),
        )
        data = out[DATA]
        if data["process_count"] != jax.process_count():
            raise CheckpointError(
                f"checkpoint {self.directory}/{step}: data-iterator state saved by "
                f"{data['process_count']} processes, this run has {jax.process_count()}"
            )
        log.info("restored checkpoint %s step %d", self.directory, step)
        return out[STATE], data["processes"][jax.process_index()], out[CONFIG]

    def wait(self) -> None:
        """Block until pending asynchronous saves are complete."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _saved_tree(state_dir: Path) -> Any:
    """The PyTree of array metadata (shape, dtype) saved in `state_dir`; no array is read."""
    handler = ocp.PyTreeCheckpointHandler()
    try:
        saved = handler.metadata(state_dir)
    finally:
        handler.close()
    return getattr(saved, "tree", saved)


def _leaf_name(path: tuple) -> str:
    """A PyTree path as "a/b/0/c", the same for a state and its saved metadata (dict keys,
    attribute names and sequence indices all become plain names)."""
    return jax.tree_util.keystr(path, simple=True, separator="/")


def _check_saved_shapes(state_dir: Path, abstract_state: Any, shown: int = 5) -> None:
    """CheckpointError naming the leaves of `abstract_state` that the PyTree saved in
    `state_dir` lacks or holds with another shape (orbax itself fails mid-read on them)."""
    saved_flat, _ = jax.tree_util.tree_flatten_with_path(_saved_tree(state_dir))
    saved_shapes = {_leaf_name(path): tuple(leaf.shape) for path, leaf in saved_flat}
    problems = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract_state)[0]:
        name = _leaf_name(path)
        if name not in saved_shapes:
            problems.append(f"{name}: not saved")
        elif saved_shapes[name] != tuple(leaf.shape):
            problems.append(f"{name}: saved {saved_shapes[name]}, expected {tuple(leaf.shape)}")
    if problems:
        more = f" (and {len(problems) - shown} more)" if len(problems) > shown else ""
        raise CheckpointError(
            f"checkpoint {state_dir}: {len(problems)} leaves do not match this run's state: "
            + "; ".join(problems[:shown])
            + more
        )


@dataclass(frozen=True)
class SavedVariables:
    """The model variables of one saved step: numpy {"params", "batch_stats"}, the run's
    resolved config as saved (a dict), the step and the step's folder."""

    variables: dict[str, Any]
    config: dict[str, Any]
    step: int
    directory: Path


def checkpoints_dir(path: str | Path) -> Path | None:
    """The checkpoint folder of `path`: a run's work directory or its `checkpoints/` folder;
    None when `path` is neither."""
    path = Path(path)
    if (path / CHECKPOINTS_DIR).is_dir():
        return path / CHECKPOINTS_DIR
    if path.name == CHECKPOINTS_DIR and path.is_dir():
        return path
    return None


def _complete_step(folder: Path, step: int | None) -> int:
    """`step`, or the latest complete step under `folder` (CheckpointError when none)."""
    manager = ocp.CheckpointManager(folder.absolute(), item_names=(STATE, CONFIG))
    try:
        steps = manager.all_steps()
    finally:
        manager.close()
    if not steps:
        raise CheckpointError(f"checkpoint: no complete training step under {folder}")
    if step is not None and step not in steps:
        raise CheckpointError(f"checkpoint: no step {step} under {folder} (steps: {sorted(steps)})")
    return max(steps) if step is None else step


def _restore_params(state_dir: Path) -> dict[str, Any]:
    """{"train": {"params", "batch_stats"}} of a saved run tree, on this process's first device;
    the optimizer moments are never read (a partial restore)."""
    saved = _saved_tree(state_dir)[TRAIN]
    wanted = {TRAIN: {k: saved[k] for k in ("params", "batch_stats") if saved.get(k)}}
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), wanted)
    handler = ocp.PyTreeCheckpointHandler()
    try:
        return handler.restore(
            state_dir,
            args=ocp.args.PyTreeRestore(
                item=target,
                restore_args=jax.tree.map(lambda _: ocp.ArrayRestoreArgs(sharding=device), target),
                partial_restore=True,
            ),
        )
    finally:
        handler.close()


def restore_variables(path: str | Path, step: int | None = None) -> SavedVariables:
    """Params and batch_stats of `step` (default: the latest complete one) of the run at `path`
    (`checkpoints_dir`), on this process's first device whatever mesh saved them.

    A partial restore: the optimizer moments (twice the parameters, 7 GB for sd15) are never
    read. Raises CheckpointError when `path` holds no checkpoint folder or no complete step.
    """
    folder = checkpoints_dir(path)
    if folder is None:
        raise CheckpointError(f"checkpoint: {path} holds no {CHECKPOINTS_DIR}/ folder")
    step = _complete_step(folder, step)
    step_dir = folder.absolute() / str(step)
    # Each item read by its own handler, without a Checkpointer: a CheckpointManager restore of
    # some items logs every item it was not asked for ('data') as "found but could not be
    # restored", and a Checkpointer looks for step metadata inside the item's folder.
    state = _restore_params(step_dir / STATE)
    json_handler = ocp.JsonCheckpointHandler()
    try:
        config = json_handler.restore(step_dir / CONFIG, args=ocp.args.JsonRestore())
    finally:
        json_handler.close()
    train_state = state[TRAIN]
    variables = {
        "params": jax.tree.map(np.asarray, train_state["params"]),
        "batch_stats": jax.tree.map(np.asarray, train_state.get("batch_stats") or {}),
    }
    return SavedVariables(variables, dict(config), int(step), folder / str(step))
