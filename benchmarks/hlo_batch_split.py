"""Split a train step's HBM traffic into a per-pair part and a part that does not grow with the
batch, by operation kind, from two optimized-HLO dumps of the same program at two batches.

Each kind's bytes b(n) at per-chip batches n1 < n2 (`o2a_jax.tpu_compile.hlo_traffic`, by
`operation_kind`) are taken as linear in n: per pair = (b(n2) - b(n1)) / (n2 - n1), batch
independent = b(n1) - n1 x per pair. Prints the table (GB per chip per step, HBM and on-chip),
the machine, then one JSON line. The dumps come from `benchmarks/tpu_compile.py --dump-hlo DIR`.

usage:
  python benchmarks/hlo_batch_split.py DIR12/v5e-2x4_sd15_train_auto_12.hlo.txt:12 \\
      DIR24/v5e-2x4_sd15_train_auto_24.hlo.txt:24
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import common

REPO = Path(__file__).resolve().parents[1]


def split_by_batch(
    small: dict[str, tuple[float, float]],
    large: dict[str, tuple[float, float]],
    n_small: int,
    n_large: int,
) -> dict[str, dict[str, float]]:
    """Per kind: {"hbm_small", "hbm_large", "hbm_per_pair", "hbm_fixed"} and the same for
    "chip_" (on-chip bytes), from `{kind: (hbm, on_chip)}` at batches n_small < n_large; a kind
    missing at one batch counts as zero there."""
    if not 0 < n_small < n_large:
        raise ValueError(f"batches: expected 0 < n1 < n2, got {n_small} and {n_large}")
    rows = {}
    for kind in sorted(set(small) | set(large)):
        row = {}
        for index, space in enumerate(("hbm", "chip")):
            a = small.get(kind, (0.0, 0.0))[index]
            b = large.get(kind, (0.0, 0.0))[index]
            per_pair = (b - a) / (n_large - n_small)
            row.update({f"{space}_small": a, f"{space}_large": b, f"{space}_per_pair": per_pair,
                        f"{space}_fixed": a - n_small * per_pair})  # fmt: skip
        rows[kind] = row
    return rows


def _dump(arg: str) -> tuple[Path, int]:
    path, sep, batch = arg.rpartition(":")
    if not sep or not batch.isdigit():
        raise argparse.ArgumentTypeError(f"expected FILE:BATCH, got {arg!r}")
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"{path}: not a file")
    return Path(path), int(batch)


def _print(rows: dict[str, dict[str, float]], n1: int, n2: int) -> None:
    print(f"{'kind':55s} {f'HBM@{n1}':>8s} {f'HBM@{n2}':>8s} {'/pair':>7s} {'fixed':>7s} "
          f"{'chip/pair':>9s} {'chip fixed':>10s}")  # fmt: skip
    total = {key: sum(row[key] for row in rows.values()) for key in next(iter(rows.values()))}
    ordered = sorted(rows.items(), key=lambda item: -item[1]["hbm_large"])
    for kind, r in [*ordered, ("total", total)]:
        print(
            f"{kind:55s} {r['hbm_small'] / 1e9:8.2f} {r['hbm_large'] / 1e9:8.2f} "
            f"{r['hbm_per_pair'] / 1e9:7.3f} {r['hbm_fixed'] / 1e9:7.2f} "
            f"{r['chip_per_pair'] / 1e9:9.3f} {r['chip_fixed'] / 1e9:10.2f}"
        )
    print("GB per chip per step; fixed = the part that does not grow with the batch")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dumps", nargs=2, type=_dump, metavar="FILE:BATCH")
    args = p.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from o2a_jax.tpu_compile import hlo_traffic

    (path1, n1), (path2, n2) = sorted(args.dumps, key=lambda d: d[1])
    small = hlo_traffic(path1.read_text()).by_kind
    large = hlo_traffic(path2.read_text()).by_kind
    rows = split_by_batch(small, large, n1, n2)
    _print(rows, n1, n2)
    machine = common.machine(with_jax=False)
    print("machine:", machine)
    print(json.dumps({"benchmark": "hlo_batch_split", "batches": [n1, n2], "machine": machine,
                      "rows": rows}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
