"""Query latents from the real VAE on `tiny`: `o2a-shards latents` stores what the model's own
`encode_query` computes, and the train step from stored latents equals the step from RGB.

One module-scoped run of the command over 4 synthetic pairs (64 x 64) with the weights of a
fresh tiny state saved as a converted checkpoint; the steps run on a 2-device mesh. `SMALL`
(no UNet attention, XLA's convolution) keeps the two train-step compiles short: the query's
VAE, the only part that differs between the two steps, is tiny's either way.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.tree_asserts import assert_trees_close

from configs.tiny import get_config
from o2a_jax.cli import shards as shards_cli
from o2a_jax.config import apply_overrides
from o2a_jax.convert.checkpoint import save_converted
from o2a_jax.data.loader import PairLoader
from o2a_jax.data.record import QUERY_LATENT
from o2a_jax.data.shards import ShardedPairSource, write_shards
from o2a_jax.data.shards.latents import LATENTS_COMMAND, LatentSidecarError, sidecar_path
from o2a_jax.data.source_factory import open_source
from o2a_jax.inference.query_latents import check_query_latents
from o2a_jax.models.one2any import One2Any
from o2a_jax.train import sharding
from o2a_jax.train.setup import setup
from o2a_jax.train.state import host_initial_state

PAIRS, BATCH = 4, 2
SMALL = ["model.unet_attention_resolutions=[]", "model.conv_impl=xla"]


def _config(root, query_input):
    cfg = apply_overrides(get_config(), SMALL)
    data = dataclasses.replace(cfg.data, source="shards", root=str(root), query_input=query_input)
    train = dataclasses.replace(cfg.train, global_batch_size=BATCH)
    return dataclasses.replace(cfg, data=data, train=train)


def _state(cfg, mesh, model):
    return host_initial_state(
        model.config, 3, setup(cfg, mesh, model).optimizer, mesh, cfg.train.shard_optimizer_state
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Shards, the tiny weights as a converted checkpoint, and the command's sidecars."""
    tmp = tmp_path_factory.mktemp("latents")
    base = get_config()
    write_shards(
        open_source(base.data), tmp / "shards", 2, crop_size=base.data.crop_size,
        max_symmetries=base.data.max_symmetries, max_pairs=PAIRS,
    )  # fmt: skip
    mesh = sharding.make_mesh(jax.devices()[:BATCH])
    cfg = _config(tmp / "shards", "rgb")
    built = setup(cfg, mesh)
    state = _state(cfg, mesh, built.model)
    host = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    save_converted(tmp / "weights", host, cfg.model)
    argv = ["latents", "--config", "tiny", "--init-from", str(tmp / "weights")]
    argv += [f"--set={o}" for o in SMALL]
    assert shards_cli.main([*argv, "--batch-per-device", "1", str(tmp / "shards")]) == 0
    return {"root": tmp / "shards", "weights": tmp / "weights", "mesh": mesh, "host": host}


def test_stored_latents_equal_the_models_own_encoder_on_the_same_crops(run):
    cfg = apply_overrides(get_config(), SMALL)
    model = One2Any(cfg.model.for_devices(jax.devices()))
    rgb = ShardedPairSource(run["root"])
    latents = ShardedPairSource(run["root"], query_input="latents")
    crops = np.stack([rgb[i]["query_rgb"] for i in range(PAIRS)])
    want = model.apply(
        {"params": run["host"]["params"]}, jnp.asarray(crops), method=One2Any.encode_query
    )
    got = np.stack([latents[i][QUERY_LATENT] for i in range(PAIRS)])
    assert got.shape == (PAIRS, 8, 8, cfg.model.vae_embed_dim) and got.dtype == np.float32
    scale = float(np.max(np.abs(want)))
    assert scale > 0.1
    np.testing.assert_allclose(got, np.asarray(want, np.float32), rtol=0, atol=2e-6 * scale)


def test_rerunning_the_command_keeps_complete_sidecars_and_refuses_other_weights(run, capsys):
    path = sidecar_path(next(run["root"].glob("*.o2ashard")))
    before = path.read_bytes()
    argv = ["latents", "--config", "tiny", "--init-from", str(run["weights"])]
    argv += [*(f"--set={o}" for o in SMALL), str(run["root"])]
    assert shards_cli.main(argv) == 0
    assert "0 sidecars written, 2 already complete" in capsys.readouterr().out
    assert path.read_bytes() == before
    bf16 = [*argv[:-1], "--set", "model.activation_dtype=bfloat16", argv[-1]]
    assert shards_cli.main(bf16) == 2  # other encoder numerics: refused, file untouched
    assert "refusing to overwrite" in capsys.readouterr().err and path.read_bytes() == before
    wider = [*argv[:-1], "--set", "model.vae_ch=64", argv[-1]]
    assert shards_cli.main(wider) == 2  # weights that do not fit the config: strict load
    assert capsys.readouterr().err.startswith("error: ")


def test_training_refuses_latents_of_other_vae_weights(run):
    cfg = _config(run["root"], "latents")
    source = open_source(cfg.data)
    params = run["host"]["params"]
    check_query_latents(cfg.data, cfg.model, source, params)  # the run's own VAE: accepted
    on_devices = jax.device_put(params, sharding.replicated(run["mesh"]))
    check_query_latents(cfg.data, cfg.model, source, on_devices)  # as a run's state holds it
    changed = jax.tree.map(lambda x: x, params)
    changed["vae"]["quant_conv"]["bias"] = params["vae"]["quant_conv"]["bias"] + 1e-3
    with pytest.raises(LatentSidecarError) as err:
        check_query_latents(cfg.data, cfg.model, source, changed)
    assert ".o2ashard.latents" in str(err.value) and LATENTS_COMMAND in str(err.value)


def _batch(cfg, mesh):
    loader = PairLoader(open_source(cfg.data), global_batch_size=BATCH, shuffle=False, prefetch=0)
    return sharding.host_to_global(next(loader), mesh)


@pytest.mark.slow
def test_train_step_from_latents_equals_the_step_from_rgb(run):
    """The real `setup` step on each batch kind from the same state. AdamW's first update is
    -lr g / (|g| + eps): with eps = 1e6 >> |g|, lr = 1e6, no decay, no clipping, each
    parameter's change is minus its gradient, so comparing the new parameters compares the
    gradients (float32 noise: the latent was computed by another program)."""
    mesh = run["mesh"]
    results = {}
    for kind in ("rgb", "latents"):
        cfg = _config(run["root"], kind)
        train = dataclasses.replace(
            cfg.train, eps=1e6, max_lr=1e6, warmup_steps=0, schedule="constant",
            weight_decay=0.0, clip_grad_norm=0.0,
        )  # fmt: skip
        cfg = dataclasses.replace(cfg, train=train)
        built = setup(cfg, mesh)
        batch = _batch(cfg, mesh)
        assert (QUERY_LATENT in batch) == (kind == "latents")
        assert ("query_rgb" in batch) == (kind == "rgb")
        state = _state(cfg, mesh, built.model)
        before = jax.device_get(state.params)
        new_state, metrics = built.step(state, batch, jax.random.PRNGKey(0))
        after = jax.device_get(new_state)
        step = jax.tree.map(lambda a, b: np.float64(a) - np.float64(b), after.params, before)
        results[kind] = (jax.device_get(metrics), step, after.batch_stats)
    metrics_r, step_r, stats_r = results["rgb"]
    metrics_l, step_l, stats_l = results["latents"]
    assert metrics_r["skipped"] == 0.0 and metrics_r["loss"] > 0.0
    for key in ("loss", "grad_norm", "update_norm", "valid_pixels", "skipped"):
        assert metrics_l[key] == pytest.approx(metrics_r[key], rel=1e-5), key
    assert all(np.all(x == 0) for x in jax.tree.leaves(step_l["vae"]))  # frozen in both
    scale = max(float(np.max(np.abs(x))) for x in jax.tree.leaves(step_r))
    assert scale > 1e-4
    for (path, got), want in zip(
        jax.tree_util.tree_leaves_with_path(step_l), jax.tree.leaves(step_r), strict=True
    ):
        np.testing.assert_allclose(
            got, want, rtol=1e-4, atol=1e-5 * scale, err_msg=jax.tree_util.keystr(path)
        )
    assert_trees_close(stats_l, stats_r)
