"""Typed training configuration: `TrainConfig` (optimisation, schedule, logging, checkpoints)
and `ParallelConfig` (the device mesh); o2a_jax.experiment combines them with the model and
data configs. Outside o2a_jax.train, which reads them: a config imports no training code.

Frozen dataclasses built on o2a_jax.config (unknown keys and wrong types raise `ConfigError`
naming the key). Steps count optimizer updates; one step consumes one global batch of
`global_batch_size` pairs spread over all devices of all processes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

from o2a_jax.config import ConfigError, check_fields


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, schedule, logging and checkpoint settings (validated on construction).

    Schedule "official" (the official `train.py`): optional linear warm-up from
    `warmup_init_lr` to `max_lr` over `warmup_steps` (not in the official recipe), then poly
    decay `max - (max - min) (i / T)^poly_power` with i = 1, 2, ... counting the updates after
    the warm-up (the first update already decays) and T = `decay_fraction * steps` minus the
    warm-up, then constant `min_lr`. Schedule "constant": `max_lr` after the warm-up.
    """

    steps: int = 200
    # Epoch-based length (the official recipe): > 0 sets steps = epochs x (pairs // batch) and
    # the decay horizon to (epochs // 2) epochs, resolved at start from the data source size
    # (`for_dataset`); 0 keeps `steps` and `decay_fraction`.
    epochs: int = 0
    # Explicit decay horizon T in steps (0: decay_fraction x steps); set by `for_dataset`.
    decay_steps: int = 0
    global_batch_size: int = 8
    seed: int = 0
    # Optimizer (AdamW; no weight decay on biases, norm scales and 1-D parameters).
    max_lr: float = 1e-4
    min_lr: float = 1e-6
    schedule: Literal["official", "constant"] = "official"
    poly_power: float = 0.9
    decay_fraction: float = 0.5
    warmup_steps: int = 0
    warmup_init_lr: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.05
    unet_lr_scale: float = 0.01
    # The VAE encoder is frozen (no gradients, no optimizer state), as in the original, whose
    # VAE is the pretrained SD-1.5 one. False trains it too: only for runs from scratch, where a
    # frozen *random* VAE would leave the query only a random 4-channel latent at 1/8 scale.
    freeze_vae: bool = True
    # Global-norm gradient clipping over the trainable parameters; 0 disables it.
    clip_grad_norm: float = 0.0
    # Micro-batches per step (sequential, exact full-batch gradient); 1 disables accumulation.
    accumulation_steps: int = 1
    # Loss.
    loss_beta: float = 0.1
    # "global": the mean over every masked pixel of the global batch (one loss, every pair
    # weighted by its pixels). "official": each device's mean over its own pixels, averaged
    # over devices (and micro-batches), as the per-GPU losses of the official DDP run give.
    loss_normalization: Literal["global", "official"] = "global"
    # BatchNorm batch statistics: per device (the original, DDP without SyncBatchNorm) or over
    # the whole `data` axis. Running statistics are averaged over devices either way.
    bn_stats: Literal["per_device", "global"] = "per_device"
    # The per-device batch of the recipe this config reproduces (the official one: 12 per GPU);
    # 0 = none. BatchNorm statistics and the "official" loss are per device (micro-batch), so
    # another per-device batch trains another step: `recipe_notes` says how, logged at start.
    recipe_device_batch: int = 0
    # ZeRO stage 2: gradients reduce-scattered and the AdamW moments split over the `data` axis
    # (each device stores and updates 1 / N of them; the parameter update is all-gathered).
    # Same numbers as replicated state up to float rounding (the reduce-scatter sums the
    # devices' contributions in another order). sd15 on 8 devices: 7.06 GB -> 0.88 GB of
    # moments and 3.53 GB -> 0.44 GB of gradients per device.
    shard_optimizer_state: bool = True
    # Robustness: stop after this many consecutive non-finite (skipped) updates. The loop reads
    # metrics at log and checkpoint steps only, so the stop comes up to log_every - 1 steps
    # after the step that reached the count (skipped updates change nothing; no checkpoint
    # is saved before the check).
    max_consecutive_skips: int = 5
    # Observability and checkpoints (intervals in steps).
    log_every: int = 10
    checkpoint_every: int = 100
    max_to_keep: int = 3
    # Epochs whose end state is saved and never deleted by max_to_keep (the official test
    # evaluates epoch 18 of 20); needs the epoch-based length, each entry in [1, epochs].
    keep_epochs: tuple[int, ...] = ()
    # Validation loss (on `data.validation`) at each epoch end, after the last step and, when
    # > 0, every this many steps (0 = epoch ends and the last step only); none at an early stop.
    validation_every: int = 0
    async_checkpoint: bool = True
    # Wall-clock budget of the training loop after the first compile, in seconds (save and stop
    # when spent); 0 = none. With several processes this budget and SIGTERM are agreed at log
    # and checkpoint steps and between them about every 5 s of steps, at most
    # max(5 s, 2 x device_prefetch steps) apart (o2a_jax.train.stop_signals).
    max_train_seconds: float = 0.0
    # Global batches placed on the devices ahead of the step that uses them; also how many
    # steps the host may dispatch ahead of the devices. Up to 2 x device_prefetch - 1 batches
    # beyond the running step's are then on the devices: not in the compiled step's
    # memory_analysis peak (the start log line gives the bytes of one batch per device).
    device_prefetch: int = 2
    # Number of steps traced by jax.profiler after the first (compiling) step; 0 = off.
    profile_steps: int = 0
    # Persistent compilation cache directory; "" = <workdir>/jax_cache.
    compile_cache_dir: str = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first out-of-range field."""
        checks = [
            ("steps", self.steps >= 1, ">= 1"),
            ("epochs", self.epochs >= 0, ">= 0 (0 = length from steps)"),
            ("decay_steps", self.decay_steps >= 0, ">= 0 (0 = decay_fraction x steps)"),
            ("global_batch_size", self.global_batch_size >= 1, ">= 1"),
            ("max_lr", self.max_lr > 0, "> 0"),
            ("min_lr", 0 <= self.min_lr <= self.max_lr, "in [0, max_lr]"),
            ("poly_power", self.poly_power > 0, "> 0"),
            ("decay_fraction", 0 < self.decay_fraction <= 1, "in (0, 1]"),
            ("warmup_steps", 0 <= self.warmup_steps < self.steps, "in [0, steps)"),
            ("warmup_init_lr", 0 <= self.warmup_init_lr <= self.max_lr, "in [0, max_lr]"),
            ("b1", 0 <= self.b1 < 1, "in [0, 1)"),
            ("b2", 0 <= self.b2 < 1, "in [0, 1)"),
            ("eps", self.eps > 0, "> 0"),
            ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("unet_lr_scale", self.unet_lr_scale >= 0, ">= 0"),
            ("clip_grad_norm", self.clip_grad_norm >= 0, ">= 0 (0 = off)"),
            ("accumulation_steps", self.accumulation_steps >= 1, ">= 1"),
            ("loss_beta", self.loss_beta > 0, "> 0"),
            ("max_consecutive_skips", self.max_consecutive_skips >= 1, ">= 1"),
            ("log_every", self.log_every >= 1, ">= 1"),
            ("checkpoint_every", self.checkpoint_every >= 1, ">= 1"),
            ("max_to_keep", self.max_to_keep >= 1, ">= 1"),
            (
                "keep_epochs",
                all(1 <= e <= self.epochs for e in self.keep_epochs),
                f"epochs in [1, train.epochs = {self.epochs}] (train.epochs > 0)",
            ),
            ("validation_every", self.validation_every >= 0, ">= 0 (0 = epoch ends only)"),
            ("profile_steps", self.profile_steps >= 0, ">= 0"),
            ("max_train_seconds", self.max_train_seconds >= 0, ">= 0 (0 = no budget)"),
            ("device_prefetch", self.device_prefetch >= 1, ">= 1"),
            ("recipe_device_batch", self.recipe_device_batch >= 0, ">= 0 (0 = no recipe)"),
        ]
        check_fields(self, checks)

    def for_dataset(self, num_pairs: int) -> TrainConfig:
        """This config with the epoch-based length resolved for a source of `num_pairs`
        pairs: steps = epochs x (num_pairs // global_batch_size) and decay_steps = (epochs //
        2) epochs (official train.py; at least 1 step); unchanged when `epochs` is 0."""
        if not self.epochs:
            return self
        per_epoch = num_pairs // self.global_batch_size
        if per_epoch < 1:
            raise ConfigError(
                f"config key 'train.epochs': the source has {num_pairs} pairs, fewer than one "
                f"global batch of {self.global_batch_size}"
            )
        return dataclasses.replace(
            self,
            steps=self.epochs * per_epoch,
            decay_steps=max((self.epochs // 2) * per_epoch, 1),
        )

    def check_devices(self, num_devices: int) -> None:
        """Raise ConfigError unless the batch splits evenly over devices and micro-batches."""
        if self.global_batch_size % num_devices:
            raise ConfigError(
                f"config key 'train.global_batch_size': {self.global_batch_size} is not divisible "
                f"by the device count {num_devices}"
            )
        per_device = self.global_batch_size // num_devices
        if per_device % self.accumulation_steps:
            raise ConfigError(
                f"config key 'train.accumulation_steps': the per-device batch {per_device} is not "
                f"divisible by {self.accumulation_steps}"
            )

    def recipe_notes(self, num_devices: int) -> list[str]:
        """How this step differs from the recipe's (`recipe_device_batch` pairs per device,
        BatchNorm statistics per device): the pairs each BatchNorm statistic and, under the
        "official" normalisation, each loss mean are taken over. Empty when they match."""
        recipe = self.recipe_device_batch
        if not recipe:
            return []
        micro = self.global_batch_size // num_devices // self.accumulation_steps
        split = (
            f"{self.global_batch_size} pairs per step over {num_devices} devices x "
            f"{self.accumulation_steps} micro-batches = {micro} per device and micro-batch "
            f"(the recipe: {recipe} per device, BatchNorm per device)"
        )
        effect = "the normalised activations, loss, gradients and running statistics change"
        notes = []
        if self.bn_stats == "global":
            notes.append(f"{split}: BatchNorm statistics pooled over the data axis; {effect}")
        elif micro != recipe:
            notes.append(
                f"{split}: BatchNorm statistics over {micro} pairs, not {recipe}; {effect}"
            )
        if self.loss_normalization == "official" and micro != recipe:
            notes.append(
                f"{split}: the 'official' loss averages {num_devices * self.accumulation_steps} "
                f"means over {micro} pairs each, not {self.global_batch_size // recipe} over "
                f"{recipe}: pairs weigh by their masked pixels within other groups"
            )
        return notes

    @property
    def steps_per_epoch(self) -> int:
        """Steps of one epoch once `for_dataset` resolved the length; 0 without epochs."""
        return self.steps // self.epochs if self.epochs else 0

    def epoch_end_steps(self, epochs: tuple[int, ...] | None = None) -> tuple[int, ...]:
        """The steps that end `epochs` (default: every epoch), after `for_dataset`."""
        chosen = range(1, self.epochs + 1) if epochs is None else epochs
        return tuple(e * self.steps_per_epoch for e in chosen)

    def validation_steps(self) -> frozenset[int]:
        """Steps after which the validation loss is computed (after `for_dataset`): each epoch
        end, every `validation_every` steps, the last step."""
        every = self.validation_every
        periodic = range(every, self.steps + 1, every) if every else ()
        return frozenset((*self.epoch_end_steps(), *periodic, self.steps))

    @property
    def frozen_groups(self) -> tuple[str, ...]:
        """Top-level parameter groups that get no gradient and no optimizer state."""
        return DEFAULT_FROZEN_GROUPS if self.freeze_vae else ALWAYS_FROZEN_GROUPS


DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
MESH_AXES = (DATA_AXIS, FSDP_AXIS)
"""The axes of the device mesh (o2a_jax.train.sharding.make_mesh), major to minor."""

ALWAYS_FROZEN_GROUPS = ("dino",)
"""Top-level parameter groups no run trains: the DINOv2 ViT of `model.query_features =
"vae+dinov2"` (official: requires_grad False, outside the optimizer)."""
DEFAULT_FROZEN_GROUPS = ("vae", *ALWAYS_FROZEN_GROUPS)
"""Top-level parameter groups a run never trains by default (`TrainConfig.freeze_vae`)."""


def _default_mesh() -> dict[str, int]:
    return {DATA_AXIS: -1, FSDP_AXIS: 1}


@dataclass(frozen=True)
class ParallelConfig:
    """The device mesh: `mesh` maps each axis of sharding.make_mesh to its size.

    `data` x `fsdp` devices: the batch splits over all of them; parameters split over `fsdp`
    (replicated over `data`) and are all-gathered for the step; with
    `train.shard_optimizer_state` the optimizer state splits over all devices (ZeRO-2), else
    like the parameters. A size of -1 (at most one axis) takes all remaining devices. Default
    {"data": -1, "fsdp": 1}: pure data parallelism over every device. Set it whole, e.g.
    `--set parallel.mesh='{"data": 4, "fsdp": 2}'`.
    """

    mesh: dict[str, int] = field(default_factory=_default_mesh)

    def __post_init__(self) -> None:
        self.validate()

    def __hash__(self) -> int:  # the dict field is not hashable
        return hash(tuple(sorted(self.mesh.items())))

    def validate(self) -> None:
        """Raise ConfigError unless `mesh` names exactly the mesh axes with sizes >= 1 or -1."""
        key = "config key 'parallel.mesh'"
        if not isinstance(self.mesh, dict):
            raise ConfigError(f"{key}: {self.mesh!r}, expected a mapping such as {_default_mesh()}")
        if set(self.mesh) != set(MESH_AXES):
            raise ConfigError(
                f"{key}: axes {sorted(self.mesh)}, expected exactly {list(MESH_AXES)}"
            )
        for name, size in self.mesh.items():
            if isinstance(size, bool) or not isinstance(size, int) or not (size >= 1 or size == -1):
                raise ConfigError(
                    f"{key}: size {size!r} of axis '{name}', expected an integer >= 1 or -1 "
                    "(all remaining devices)"
                )
        if list(self.mesh.values()).count(-1) > 1:
            raise ConfigError(f"{key}: {self.mesh}, at most one axis may be -1")

    def resolve(self, num_devices: int) -> dict[str, int]:
        """{"data": D, "fsdp": F} (mesh order) with -1 filled in and D * F = `num_devices`.

        Raises ConfigError naming `parallel.mesh` when the sizes do not fit the device count.
        """
        fixed = math.prod(size for size in self.mesh.values() if size != -1)
        sizes = dict(self.mesh)
        for name, size in self.mesh.items():
            if size == -1:
                sizes[name] = num_devices // fixed if num_devices % fixed == 0 else 0
        if math.prod(sizes.values()) != num_devices:
            raise ConfigError(
                f"config key 'parallel.mesh': {self.mesh} does not fit the {num_devices} "
                f"devices (the product of the sizes must be the device count)"
            )
        return {name: sizes[name] for name in MESH_AXES}
