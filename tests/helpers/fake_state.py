"""A train state of the fake model (helpers.fake_model) and its abstract twin, for the checkpoint
tests and the restore scripts they run in subprocesses."""

import jax
import jax.numpy as jnp

from helpers.fake_model import FakeOne2Any
from o2a_jax.run_config import TrainConfig
from o2a_jax.train import sharding
from o2a_jax.train.optim import make_optimizer
from o2a_jax.train.state import make_init_fn


def fake_train_state(mesh):
    """(init function, a train state of FakeOne2Any replicated over `mesh`), from seed 3."""
    model = FakeOne2Any()
    params = jax.eval_shape(
        lambda r: model.init(r, jnp.zeros((1, 8, 8, 3)), jnp.zeros((1, 8, 8, 7)), train=False),
        jax.random.PRNGKey(0),
    )["params"]
    opt = make_optimizer(TrainConfig(), params)
    init = make_init_fn(model, opt, 8)
    state = jax.jit(init, out_shardings=sharding.replicated(mesh))(jax.random.PRNGKey(3))
    return init, state


def abstract_train_state(init, mesh):
    """ShapeDtypeStructs of `init`'s state, replicated over `mesh` (a restore target)."""
    shapes = jax.eval_shape(init, jax.random.PRNGKey(0))
    return sharding.structs(shapes, sharding.replicated(mesh))
