"""restore_variables: the model variables of a training checkpoint, nothing else, quietly."""

import logging

import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.checkpoint import Checkpointer, CheckpointError, restore_variables, run_tree


def _save_run(folder, steps=(1, 2)):
    """A training checkpoint folder: state (params, batch_stats, optimizer moments), the loader's
    data state and the config, at each of `steps` (params scaled by the step)."""
    checkpointer = Checkpointer(folder, max_to_keep=5, async_save=False)
    for step in steps:
        train = {
            "params": {"w": jnp.full((3, 2), float(step)), "b": jnp.arange(2.0)},
            "batch_stats": {"mean": jnp.ones(4) * step},
            "opt_state": {"mu": jnp.zeros((3, 2)), "nu": jnp.zeros((3, 2))},
            "step": jnp.asarray(step),
        }
        checkpointer.save(step, run_tree(train, jnp.zeros(2, jnp.uint32)), {"epoch": 0}, {"k": 1})
    checkpointer.close()


def test_the_latest_or_a_chosen_step_gives_params_batch_stats_and_config(tmp_path, caplog):
    _save_run(tmp_path / "checkpoints")
    with caplog.at_level(logging.INFO):
        latest = restore_variables(tmp_path)
    assert latest.step == 2 and latest.config == {"k": 1}
    assert set(latest.variables) == {"params", "batch_stats"}
    np.testing.assert_array_equal(latest.variables["params"]["w"], np.full((3, 2), 2.0))
    np.testing.assert_array_equal(latest.variables["batch_stats"]["mean"], np.full(4, 2.0))
    # The loader state ('data') is not asked for: orbax must not report it as unrestored.
    assert not [r for r in caplog.records if "could not be restored" in r.getMessage()]
    first = restore_variables(tmp_path / "checkpoints", step=1)
    np.testing.assert_array_equal(first.variables["params"]["w"], np.full((3, 2), 1.0))


def test_a_missing_step_or_folder_is_a_checkpoint_error(tmp_path):
    _save_run(tmp_path / "checkpoints", steps=(3,))
    with pytest.raises(CheckpointError, match=r"no step 7 under .* \(steps: \[3\]\)"):
        restore_variables(tmp_path, step=7)
    with pytest.raises(CheckpointError, match="holds no checkpoints/ folder"):
        restore_variables(tmp_path / "elsewhere")
    (tmp_path / "empty" / "checkpoints").mkdir(parents=True)
    with pytest.raises(CheckpointError, match="no complete training step"):
        restore_variables(tmp_path / "empty")
