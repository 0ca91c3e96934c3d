"""Compile-only accelerator checks: the train step and the eval forward for a named TPU topology.

With `libtpu` installed (the `tpu` extra), a host without any TPU compiles for a TPU topology
(`jax.experimental.topologies`): the programs are lowered on ShapeDtypeStructs sharded over the
topology's devices and compiled by the TPU compiler, which reports per-chip memory
(`memory_analysis`) and its cost model (`cost_analysis`: FLOPs, bytes accessed). Nothing runs.
Set `JAX_PLATFORMS=cpu` on such a host; with two libtpu processes at once also
`ALLOW_MULTIPLE_LIBTPU_LOAD=1`. `cost_analysis()["optimal_seconds"]` is not used (it came out
negative); the roofline step time is `max(FLOPs / peak FLOP/s, bytes / HBM bandwidth)` with the
chip's published figures (`o2a_jax.hardware.TPU_GENERATIONS`, `tpu_generation`).

`train_step_program` lowers the real train step (`o2a_jax.train.setup`: the config's dtype,
remat, ZeRO-2 and frozen groups); `eval_program` lowers the jitted eval step (forward + pose
solver) with its variables replicated and the batch split over the chips. The model's conv
algorithms are resolved for the topology's platform (`ModelConfig.for_devices`): "auto" gives
XLA's convolution on a TPU.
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

from o2a_jax.data.record import PAIR_FIELDS, QUERY_LATENT, field_shape
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.hardware import GIB, DevicePeak, cost_figures, memory_figures, roofline
from o2a_jax.inference.pose_step import make_pose_step
from o2a_jax.inference.predictors import model_predictor
from o2a_jax.inference.solver import make_solver
from o2a_jax.models.one2any import One2Any, query_latent_shape
from o2a_jax.models.structure import abstract_variables, model_structure
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d
from o2a_jax.train import sharding
from o2a_jax.train.setup import setup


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


def batch_structs(cfg: ExperimentConfig, batch: int, placement) -> dict[str, Any]:
    """ShapeDtypeStructs of a pair batch (o2a_jax.data.record fields) of `batch` pairs; under
    `data.query_input = "latents"` with the float32 `query_latent` in place of `query_rgb`, so
    the train step compiles without the VAE."""
    crop, symmetries = cfg.data.crop_size, cfg.data.max_symmetries
    out = {
        name: jax.ShapeDtypeStruct(
            (batch, *field_shape(spec, crop, symmetries)), spec.dtype, sharding=placement
        )
        for name, spec in PAIR_FIELDS.items()
    }
    if cfg.data.query_input == "latents":
        del out["query_rgb"]
        shape = (batch, *query_latent_shape(cfg.model, crop))
        out[QUERY_LATENT] = jax.ShapeDtypeStruct(shape, jnp.float32, sharding=placement)
    return out


def train_step_program(cfg: ExperimentConfig, devices: list, per_chip_batch: int):
    """(lowered train step, declared state shardings) for `cfg` on `devices` at
    `per_chip_batch` pairs per chip (global batch = per_chip_batch x chips), on the mesh of
    `cfg.parallel.mesh` (data x fsdp)."""
    mesh = sharding.make_mesh(devices, cfg.parallel.resolve(len(devices)))
    global_batch = per_chip_batch * mesh.size
    tc = dataclasses.replace(cfg.train, global_batch_size=global_batch)
    built = setup(dataclasses.replace(cfg, train=tc), mesh)
    batch = batch_structs(cfg, global_batch, sharding.batch_sharding(mesh))
    rng = jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=sharding.replicated(mesh))
    return built.step.lower(built.abstract, batch, rng), built.shardings


def eval_program(cfg: ExperimentConfig, devices: list, per_chip_batch: int):
    """The lowered eval step (model forward + default pose solver) for `cfg` on `devices`:
    variables replicated, `per_chip_batch` pairs per chip split over the chips (the query as
    RGB whatever `data.query_input` says: evaluation has no stored latents)."""
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, query_input="rgb"))
    mesh = sharding.make_mesh(devices)
    model = One2Any(cfg.model.for_devices(devices))
    variables = sharding.structs(
        abstract_variables(model, cfg.data.crop_size), sharding.replicated(mesh)
    )
    batch = batch_structs(cfg, per_chip_batch * mesh.size, sharding.batch_sharding(mesh))
    key = jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=sharding.replicated(mesh))
    step = make_pose_step(model_predictor(model), make_solver())
    return step.lower(variables, batch, key)


def forward_program(cfg: ExperimentConfig, devices: list, batch: int):
    """The lowered model forward alone (inference mode) of `batch` pairs on `devices[0]`."""
    model = One2Any(cfg.model.for_devices(devices))
    placement = NamedSharding(jax.sharding.Mesh(np.asarray(devices[:1]), ("data",)), P())
    size = cfg.data.crop_size
    variables = sharding.structs(abstract_variables(model, size), placement)
    query = jax.ShapeDtypeStruct((batch, size, size, 3), jnp.float32, sharding=placement)
    ref = jax.ShapeDtypeStruct((batch, size, size, 7), jnp.float32, sharding=placement)
    forward = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False)["pred_nocs"])
    return forward.lower(variables, query, ref)


def model_convolutions(cfg: ExperimentConfig) -> int:
    """Number of Conv2d and ConvTranspose2d modules of One2Any(cfg.model)."""
    _, types = model_structure(cfg.model)
    return sum(t in (Conv2d, ConvTranspose2d) for t in types.values())


def count_ops(lowered_text: str, op: str) -> int:
    """Occurrences of StableHLO `op` (e.g. "convolution", "dot_general") in lowered text."""
    return len(re.findall(rf"\bstablehlo\.{op}\b", lowered_text))


_SHAPE = re.compile(
    r"\b(pred|s4|u4|s8|u8|s16|u16|bf16|f16|s32|u32|f32|s64|u64|f64|f8e4m3fn|f8e5m2)"
    r"\[([0-9,]*)\](\{[^}]*\})?"
)
_ITEM_BYTES = {"pred": 1, "s4": 0.5, "u4": 0.5, "s8": 1, "u8": 1, "f8e4m3fn": 1, "f8e5m2": 1,
               "s16": 2, "u16": 2, "bf16": 2, "f16": 2}  # fmt: skip
_MEMORY_SPACE = re.compile(r"S\((\d+)\)")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*?) ([a-z][a-z0-9-]*)\((.*?)\)(?:, |$)")
_COMPUTATION = re.compile(r"^(?:ENTRY )?%([\w.\-]+) ")
_NO_TRAFFIC = (
    "parameter", "constant", "tuple", "get-tuple-element", "bitcast", "after-all",
    "partition-id", "replica-id", "copy-done", "slice-done", "collective-permute-done",
    "all-gather-done", "all-reduce-done", "send-done", "recv-done",
)  # fmt: skip


def _shapes(text: str) -> list[tuple[float, int]]:
    """(bytes, memory space) of every array shape in `text`, in order (space 0 = HBM)."""
    out = []
    for dtype, dims, layout in _SHAPE.findall(text):
        n = 1
        for d in dims.split(","):
            n *= int(d) if d else 1
        space = _MEMORY_SPACE.search(layout or "")
        item = _ITEM_BYTES.get(dtype, 8 if dtype.endswith("64") else 4)
        out.append((n * item, int(space.group(1)) if space else 0))
    return out


@dataclass(frozen=True)
class HloTraffic:
    """Bytes read and written per step by an optimized HLO module, split by memory space.

    hbm_bytes: operands and outputs in the default memory space (device HBM); on_chip_bytes:
    those in other spaces (on TPU the compiler's memory-space assignment puts prefetched
    operands and small temporaries in on-chip memory, S(1) in the HLO text); by_scope: model
    scope -> (hbm, on-chip) bytes; by_kind: `operation_kind` -> (hbm, on-chip) bytes.
    """

    hbm_bytes: float
    on_chip_bytes: float
    by_scope: dict[str, tuple[float, float]]
    by_kind: dict[str, tuple[float, float]]


def _instruction_traffic(
    shape: str, op: str, args: list[str], table: dict[str, str], line: str = ""
):
    """[(bytes, space)] one instruction reads and writes: its operands and outputs; an async
    copy / slice / collective reads its source and writes its destination once."""
    if op in _NO_TRAFFIC:
        return []
    if op == "custom-call" and 'custom_call_target="ConcatBitcast"' in line:
        return []  # TPU: joins the slices it aliases in place (a prefetch in pieces), no copy
    outputs = _shapes(shape)
    operands = [x for a in args if a in table for x in _shapes(table[a])]
    if op == "copy-start":  # (destination, source alias, context)
        return operands + outputs[:1]
    if op == "slice-start":  # ((operand alias), result, context): the slice is read, then written
        result = outputs[1:2]
        return [(b, operands[0][1] if operands else 0) for b, _ in result] + result
    if op.endswith("-start"):  # collective-permute-start: (operand alias, result, contexts)
        return operands + outputs[1:2]
    return operands + outputs


_COLLECTIVES = ("all-gather", "reduce-scatter", "all-reduce", "collective-permute", "all-to-all")
_WRAPPERS = ("jit(", "jvp(", "transpose(", "One2Any", "checkpoint", "remat", "shard_map")


def operation_kind(op: str, op_name: str, fused_root: str | None) -> str:
    """What an instruction of the train step does, "<part>: <class>". part: "model forward" /
    "model backward" (`jvp(One2Any)` / `transpose(jvp(One2Any))` in its op_name), "loss and
    per-device work" (other ops under shard_map), "update, norms, skip guard" (the step's ops
    outside shard_map: the optimizer and what `apply_gradients` computes), "(no metadata)";
    class: "collective", "copy / prefetch", "dtype cast" (a fusion whose root converts, or a
    convert), "compute"."""
    if op.startswith(_COLLECTIVES) or "reduce_scatter" in op_name or "all_gather" in op_name:
        kind = "collective"
    elif op in ("copy", "copy-start", "slice-start"):
        kind = "copy / prefetch"
    elif op == "convert" or fused_root == "convert":
        kind = "dtype cast"
    else:
        kind = "compute"
    if "transpose(jvp(One2Any))" in op_name:
        part = "model backward"
    elif "jvp(One2Any)" in op_name:
        part = "model forward"
    elif "shard_map" in op_name:
        part = "loss and per-device work"
    elif op_name:
        part = "update, norms, skip guard"
    else:
        part = "(no metadata)"
    return f"{part}: {kind}"


def _computations(hlo_text: str) -> tuple[str, dict[str, list[str]]]:
    """(entry name, {computation name: its instruction lines}) of an HLO module's text."""
    computations: dict[str, list[str]] = {}
    entry, current = None, None
    for line in hlo_text.splitlines():
        if line.startswith("}"):
            current = None
            continue
        head = _COMPUTATION.match(line)
        if head and line.rstrip().endswith("{"):
            current = head.group(1)
            computations[current] = []
            if line.startswith("ENTRY "):
                entry = current
            continue
        if current is not None:
            computations[current].append(line)
    if entry is None:
        raise ValueError("hlo_text: no ENTRY computation (expected an optimized HLO module)")
    return entry, computations


def _root_op(lines: list[str]) -> str | None:
    """The opcode of a computation's ROOT instruction."""
    for line in lines:
        if line.lstrip().startswith("ROOT "):
            m = _INSTRUCTION.match(line)
            return m.group(3) if m else None
    return None


def _scope(op_name: str, depth: int) -> str:
    if not op_name:
        return "(no scope)"
    parts = [q for q in op_name.split("/") if not q.startswith(_WRAPPERS)]
    return "/".join(parts[:depth]) or "(top)"


def hlo_traffic(hlo_text: str, depth: int = 3) -> HloTraffic:
    """Per-step traffic of an optimized HLO module (`compiled.as_text()` or a `--dump-hlo` file)
    from the shapes in its text: every instruction of the entry computation reads its operands
    and writes its outputs once (a fusion's internals stay on chip), a `while` loop adds its
    body's traffic times its known trip count (1 when unknown), by the memory space each
    shape's layout names. Summed by the first `depth` parts of the model scope of the
    instruction's `op_name` metadata (e.g. "unet/input_blocks_1_1/...") and by
    `operation_kind`. An estimate: the compiler's cost analysis also counts windowed re-reads
    inside convolutions and does not split memory spaces."""
    entry, computations = _computations(hlo_text)
    by_scope: dict[str, list[float]] = {}
    by_kind: dict[str, list[float]] = {}

    def visit(name: str, times: float, seen: tuple[str, ...]) -> None:
        lines = computations.get(name, [])
        matches = [m for m in map(_INSTRUCTION.match, lines) if m is not None]
        table = {m.group(1): m.group(2) for m in matches}
        for m in matches:
            _, shape, op, args = m.groups()
            line = m.string
            if op == "while":
                body = re.search(r"body=%([\w.\-]+)", line)
                trips = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', line)
                if body and body.group(1) not in seen:
                    n = int(trips.group(1)) if trips else 1
                    visit(body.group(1), times * n, (*seen, body.group(1)))
                continue
            name_match = re.search(r'op_name="([^"]*)"', line)
            op_name = name_match.group(1) if name_match else ""
            called = re.search(r"calls=%([\w.\-]+)", line)
            root = _root_op(computations.get(called.group(1), [])) if called else None
            scope_bytes = by_scope.setdefault(_scope(op_name, depth), [0.0, 0.0])
            kind_bytes = by_kind.setdefault(operation_kind(op, op_name, root), [0.0, 0.0])
            operands = re.findall(r"%([\w.\-]+)", args)
            for size, space in _instruction_traffic(shape, op, operands, table, line):
                for acc in (scope_bytes, kind_bytes):
                    acc[0 if space == 0 else 1] += size * times

    visit(entry, 1.0, (entry,))
    return HloTraffic(
        hbm_bytes=sum(v[0] for v in by_scope.values()),
        on_chip_bytes=sum(v[1] for v in by_scope.values()),
        by_scope=_by_size(by_scope),
        by_kind=_by_size(by_kind),
    )


def _by_size(table: dict[str, list[float]]) -> dict[str, tuple[float, float]]:
    return dict(sorted(((k, (v[0], v[1])) for k, v in table.items()), key=lambda kv: -sum(kv[1])))


def compile_and_analyse(
    lowered, chip: DevicePeak, pairs_per_chip: int
) -> tuple[Any, dict[str, Any]]:
    """Compile `lowered`; returns (compiled, its per-chip figures: argument / output / alias /
    temporary / peak bytes, FLOPs, bytes accessed, roofline step seconds (FLOP and memory
    bound, and their max), pairs/s per chip at that time, compile seconds)."""
    start = time.perf_counter()
    compiled = lowered.compile()
    seconds = time.perf_counter() - start
    out = memory_figures(compiled)
    flops, traffic = cost_figures(compiled)
    out.update(
        flops=flops,
        bytes_accessed=traffic,
        **roofline(flops, traffic, chip, pairs_per_chip, out["peak_bytes"], chip.hbm_bytes),
        hbm_gib=chip.hbm_bytes / GIB,
        compile_seconds=seconds,
    )
    return compiled, out
