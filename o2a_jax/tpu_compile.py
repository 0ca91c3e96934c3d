"""Compile-only accelerator checks: the train step and the eval forward for a named TPU topology.

With `libtpu` installed (the `tpu` extra), a host without any TPU compiles for a TPU topology
(`jax.experimental.topologies`): the programs are lowered on ShapeDtypeStructs sharded over the
topology's devices and compiled by the TPU compiler, which reports per-chip memory
(`memory_analysis`) and its cost model (`cost_analysis`: FLOPs, bytes accessed). Nothing runs.
Set `JAX_PLATFORMS=cpu` on such a host; with two libtpu processes at once also
`ALLOW_MULTIPLE_LIBTPU_LOAD=1`. `cost_analysis()["optimal_seconds"]` is not used (it came out
negative); the roofline step time is `max(FLOPs / peak FLOP/s, bytes / HBM bandwidth)` with the
chip's published figures (`CHIPS`).

`train_step_program` lowers the real `train_lib` step (the config's dtype, remat, ZeRO-2 and
frozen groups); `eval_program` lowers the jitted eval step (forward + pose solver) with its
variables replicated and the batch split over the chips. The model's conv algorithms are
resolved for the topology's platform (`ModelConfig.for_devices`): "auto" gives XLA's
convolution on a TPU.
"""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from o2a_jax import parallel, train_lib
from o2a_jax.data.record import PAIR_FIELDS, field_shape
from o2a_jax.eval.predictors import model_predictor
from o2a_jax.eval.runner import make_pose_step
from o2a_jax.eval.solver import make_solver
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import model_structure
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d
from o2a_jax.optim import make_optimizer
from o2a_jax.train_config import ExperimentConfig

GIB = 1024**3


@dataclass(frozen=True)
class Chip:
    """Published per-chip figures of a TPU generation: HBM (GiB), peak bf16 FLOP/s, HBM
    bandwidth (bytes/s)."""

    name: str
    hbm_gib: float
    peak_flops: float
    hbm_bytes_per_s: float


# Google Cloud TPU documentation (system architecture pages), per chip.
CHIPS = {
    "v4": Chip("v4", 32.0, 275e12, 1228e9),
    "v5e": Chip("v5e", 16.0, 197e12, 819e9),
    "v5p": Chip("v5p", 95.0, 459e12, 2765e9),
    "v6e": Chip("v6e", 32.0, 918e12, 1640e9),
}


def chip_of(topology: str) -> Chip:
    """The `Chip` of a topology name such as "v5e:2x2" or "v4:2x2x1"."""
    generation = topology.split(":")[0].lower()
    if generation not in CHIPS:
        raise ValueError(f"topology {topology!r}: unknown TPU generation, known {sorted(CHIPS)}")
    return CHIPS[generation]


def tpu_devices(topology: str) -> list:
    """The devices of TPU `topology` (e.g. "v5e:2x2"), compile targets only (needs libtpu)."""
    from jax.experimental import topologies

    try:
        desc = topologies.get_topology_desc(topology_name=topology, platform="tpu")
    except Exception as err:  # libtpu missing or the name unknown to it
        raise RuntimeError(
            f"topology {topology!r}: cannot get its devices ({err}); install the `tpu` extra "
            "(libtpu) and use a name like v5e:2x2, v4:2x2x1, v5p:2x2x1"
        ) from err
    return list(desc.devices)


def batch_structs(cfg: ExperimentConfig, batch: int, sharding) -> dict[str, Any]:
    """ShapeDtypeStructs of a pair batch (o2a_jax.data.record fields) of `batch` pairs."""
    crop, symmetries = cfg.data.crop_size, cfg.data.max_symmetries
    return {
        name: jax.ShapeDtypeStruct(
            (batch, *field_shape(spec, crop, symmetries)), spec.dtype, sharding=sharding
        )
        for name, spec in PAIR_FIELDS.items()
    }


def train_step_program(cfg: ExperimentConfig, devices: list, per_chip_batch: int):
    """(lowered train step, declared state shardings) for `cfg` on `devices` at
    `per_chip_batch` pairs per chip (global batch = per_chip_batch x chips), on the mesh of
    `cfg.parallel.mesh` (data x fsdp)."""
    mesh = parallel.make_mesh(devices, cfg.parallel.resolve(len(devices)))
    global_batch = per_chip_batch * mesh.size
    tc = dataclasses.replace(cfg.train, global_batch_size=global_batch)
    model = train_lib.build_model(cfg, devices)
    optimizer = make_optimizer(tc, train_lib.abstract_params(model, cfg.data.crop_size))
    init = train_lib.make_init_fn(model, optimizer, cfg.data.crop_size)
    state, shardings = train_lib.abstract_state(init, mesh, tc.shard_optimizer_state)
    step = train_lib.make_train_step(model=model, optimizer=optimizer, train_cfg=tc, mesh=mesh)
    batch = batch_structs(cfg, global_batch, parallel.batch_sharding(mesh))
    rng = jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=parallel.replicated(mesh))
    return step.lower(state, batch, rng), shardings


def _abstract_variables(model: One2Any, size: int, sharding) -> Any:
    """ShapeDtypeStructs of `model`'s variables at crop `size`, every leaf with `sharding`."""
    shapes = jax.eval_shape(
        lambda r: model.init(r, *train_lib.dummy_inputs(1, size), train=False),
        jax.random.PRNGKey(0),
    )
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)


def eval_program(cfg: ExperimentConfig, devices: list, per_chip_batch: int):
    """The lowered eval step (model forward + default pose solver) for `cfg` on `devices`:
    variables replicated, `per_chip_batch` pairs per chip split over the chips."""
    mesh = parallel.make_mesh(devices)
    model = One2Any(cfg.model.for_devices(devices))
    variables = _abstract_variables(model, cfg.data.crop_size, parallel.replicated(mesh))
    batch = batch_structs(cfg, per_chip_batch * mesh.size, parallel.batch_sharding(mesh))
    key = jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=parallel.replicated(mesh))
    step = make_pose_step(model_predictor(model), make_solver())
    return step.lower(variables, batch, key)


def forward_program(cfg: ExperimentConfig, devices: list, batch: int):
    """The lowered model forward alone (inference mode) of `batch` pairs on `devices[0]`."""
    model = One2Any(cfg.model.for_devices(devices))
    sharding = NamedSharding(jax.sharding.Mesh(np.asarray(devices[:1]), ("data",)), P())
    size = cfg.data.crop_size
    variables = _abstract_variables(model, size, sharding)
    query = jax.ShapeDtypeStruct((batch, size, size, 3), jnp.float32, sharding=sharding)
    ref = jax.ShapeDtypeStruct((batch, size, size, 7), jnp.float32, sharding=sharding)
    forward = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False)["pred_nocs"])
    return forward.lower(variables, query, ref)


def model_convolutions(cfg: ExperimentConfig) -> int:
    """Number of Conv2d and ConvTranspose2d modules of One2Any(cfg.model)."""
    _, types = model_structure(cfg.model)
    return sum(t in (Conv2d, ConvTranspose2d) for t in types.values())


def count_ops(lowered_text: str, op: str) -> int:
    """Occurrences of StableHLO `op` (e.g. "convolution", "dot_general") in lowered text."""
    return len(re.findall(rf"\bstablehlo\.{op}\b", lowered_text))


_SHAPE = re.compile(r"\b(pred|s8|u8|s16|u16|bf16|f16|s32|u32|f32|s64|u64|f64)\[([0-9,]*)\]")
_ITEM_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "bf16": 2, "f16": 2}
_NO_TRAFFIC = ("parameter", "constant", "tuple", "get-tuple-element", "bitcast", "after-all")


def _shape_bytes(text: str) -> int:
    total = 0
    for dtype, dims in _SHAPE.findall(text):
        n = 1
        for d in dims.split(","):
            n *= int(d) if d else 1
        total += n * _ITEM_BYTES.get(dtype, 8 if dtype.endswith("64") else 4)
    return total


def traffic_by_scope(hlo_text: str, depth: int = 3) -> dict[str, int]:
    """Bytes read and written by each top-level instruction of the optimized HLO's entry
    computation (operands + outputs, from the shapes in the text), summed by the first `depth`
    parts of the model scope in its `op_name` metadata (e.g. "unet/input_blocks_1_1/..."), as a
    breakdown of `cost_analysis()["bytes accessed"]` (an approximation: nested computations,
    e.g. loop bodies, are counted where they are called)."""
    out: dict[str, int] = {}
    in_entry = False
    for line in hlo_text.splitlines():
        if line.startswith("ENTRY "):
            in_entry = True
            continue
        if not in_entry:
            continue
        if line.startswith("}"):
            break
        if " = " not in line:
            continue
        body = line.split(" = ", 1)[1]
        head = body.split(", metadata=")[0]
        opcode = re.search(r"\}?\s*([a-z][a-z0-9-]*)\(", head)
        if opcode is None or opcode.group(1) in _NO_TRAFFIC:
            continue
        name = re.search(r'op_name="([^"]*)"', line)
        scope = "(no scope)"
        if name:
            wrappers = ("jit(", "jvp(", "transpose(", "One2Any", "checkpoint", "remat", "rematted")
            parts = [p for p in name.group(1).split("/") if not p.startswith(wrappers)]
            scope = "/".join(parts[:depth]) or "(top)"
        out[scope] = out.get(scope, 0) + _shape_bytes(head.split(", calls=")[0])
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def memory_figures(compiled) -> dict[str, int]:
    """Per-device argument / output / alias / temporary bytes of a compiled program and its
    peak: donated arguments alias outputs, so peak = arguments + temporaries + outputs not
    aliased. Any backend's compiled executable."""
    mem = compiled.memory_analysis()
    out = {
        "argument_bytes": int(mem.argument_size_in_bytes),
        "output_bytes": int(mem.output_size_in_bytes),
        "alias_bytes": int(mem.alias_size_in_bytes),
        "temp_bytes": int(mem.temp_size_in_bytes),
    }
    out["peak_bytes"] = (
        out["argument_bytes"] + out["temp_bytes"] + out["output_bytes"] - out["alias_bytes"]
    )
    return out


def compile_and_analyse(lowered, chip: Chip, pairs_per_chip: int) -> tuple[Any, dict[str, Any]]:
    """Compile `lowered`; returns (compiled, its per-chip figures: argument / output / alias /
    temporary / peak bytes, FLOPs, bytes accessed, roofline step seconds (FLOP and memory
    bound, and their max), pairs/s per chip at that time, compile seconds)."""
    start = time.perf_counter()
    compiled = lowered.compile()
    seconds = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    out = memory_figures(compiled)
    flops, traffic = float(cost.get("flops", 0.0)), float(cost.get("bytes accessed", 0.0))
    flop_s, memory_s = flops / chip.peak_flops, traffic / chip.hbm_bytes_per_s
    step_s = max(flop_s, memory_s)
    out.update(
        flops=flops,
        bytes_accessed=traffic,
        flop_seconds=flop_s,
        memory_seconds=memory_s,
        roofline_seconds=step_s,
        pairs_per_s=pairs_per_chip / step_s if step_s > 0 else float("nan"),
        peak_gib=out["peak_bytes"] / GIB,
        hbm_gib=chip.hbm_gib,
        fits=out["peak_bytes"] <= chip.hbm_gib * GIB,
        compile_seconds=seconds,
    )
    return compiled, out
