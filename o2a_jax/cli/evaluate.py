"""Evaluate a One2Any checkpoint on one of the paper's protocols (flags only; see o2a_jax.eval).

    python eval.py                                   # ./workdir/tiny on held-out synthetic objects
    python eval.py --checkpoint workdir/tiny --dataset linemod --data-root /data/lm \
        --workdir eval_out/lm --metrics-mode official --batch-size 8 --max-pairs 500

Datasets: synthetic, linemod, lmo, ycbv, ycbv_tracking, tless, real275, tyol (an unknown name
lists them). Reports (results.json, report.md, the BOP results METHOD_DATASET-SPLIT.csv, e.g.
o2a_lmo-test.csv, recall_*.png, hist_*.png, overlays/) go to --workdir.
"""

from __future__ import annotations

import argparse

from o2a_jax.checkpoint import CheckpointError
from o2a_jax.command import EXIT_OK, bad_input, run_main, setup_logging
from o2a_jax.eval.failures import UNSCORABLE_POLICIES
from o2a_jax.eval.metric_registry import METRICS
from o2a_jax.eval.pipeline import EvalRequest, evaluate
from o2a_jax.eval.protocols import get_protocol, known_protocols
from o2a_jax.eval.reports import DEFAULT_METHOD_NAME
from o2a_jax.eval.sources import DatasetOptions
from o2a_jax.inference.loading import load_experiment_config
from o2a_jax.inference.solver import SolverSettings
from o2a_jax.metrics.mode import MODES


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--config",
        help="configs/<name>.py (get_config()) or a config JSON; "
        "default: the checkpoint's own config",
    )
    p.add_argument(
        "--checkpoint",
        default="workdir/tiny",
        help="train.py work directory (latest step) or converted checkpoint",
    )
    p.add_argument(
        "--dataset",
        default="synthetic",
        help=f"protocol name, one of: {', '.join(known_protocols())}",
    )
    p.add_argument("--data-root", help="dataset folder (not needed for synthetic)")
    p.add_argument("--workdir", help="output folder (default eval_out/<dataset>)")
    p.add_argument("--max-pairs", type=int, help="evaluate at most this many pairs")
    p.add_argument("--metrics-mode", default="default", choices=MODES)
    p.add_argument(
        "--solver",
        choices=("official", "default"),
        help="pose solver, independent of --metrics-mode (default: the metrics mode's own)",
    )
    p.add_argument(
        "--unscorable",
        choices=UNSCORABLE_POLICIES,
        help="an unsolvable query: 'failure' in every metric, or 'official' (scored with the "
        "fallback pose T_ref, as the official code does); default: the metrics mode's own",
    )
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument(
        "--metrics",
        nargs="+",
        default=(),
        choices=tuple(METRICS),
        metavar="METRIC",
        help=f"metrics added to the protocol's, one or more of: {', '.join(METRICS)} (e.g. "
        "`--metrics ar` for the BOP AR on linemod / lmo)",
    )
    p.add_argument(
        "--method-name",
        default=DEFAULT_METHOD_NAME,
        help="METHOD of the BOP results file METHOD_DATASET-SPLIT.csv (non-empty, no '_': the "
        "BOP toolkit splits the name at '_')",
    )
    _add_dataset_flags(p)
    return p.parse_args(argv)


def _add_dataset_flags(p: argparse.ArgumentParser) -> None:
    """The flags of `DatasetOptions`: targets, pair list, models_info and unit checks."""
    p.add_argument(
        "--all-targets",
        action="store_true",
        help="every annotated instance, even where test_targets_bop19.json lists the targets "
        "(linemod, lmo, ycbv, ycbv_tracking, tless; refused for real275 / tyol, which follow "
        "their pair lists)",
    )
    p.add_argument(
        "--targets",
        metavar="FILE",
        help="a BOP target list to apply (opts tyol in; default: the data root's "
        "test_targets_bop19.json where the protocol uses BOP targets); absolute, else relative "
        "to the working directory, else to --data-root",
    )
    p.add_argument(
        "--pair-list",
        metavar="FILE",
        help="the Oryon instance_list.txt (real275, tyol; refused elsewhere), needed when the "
        "folder holds several; absolute, else relative to the working directory, else to "
        "--data-root",
    )
    p.add_argument(
        "--allow-missing-models-info",
        action="store_true",
        help="real275 without obj_models/real_test/models_info.json: diameters from the 6 "
        "extreme vertices and no symmetries, written into results.json and report.md",
    )
    p.add_argument(
        "--accept-unit-mismatch",
        action="store_true",
        help="evaluate a dataset whose unit plausibility checks fail (model extent vs diameter, "
        "GT depth vs depth map, 8-bit depth PNG), with a warning",
    )


def dataset_options(args: argparse.Namespace) -> DatasetOptions:
    """The `DatasetOptions` of the dataset flags."""
    return DatasetOptions(
        all_targets=args.all_targets,
        targets_file=args.targets,
        pair_list=args.pair_list,
        allow_missing_models_info=args.allow_missing_models_info,
        accept_unit_mismatch=args.accept_unit_mismatch,
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging()
    try:
        get_protocol(args.dataset)
        config = load_experiment_config(args.config) if args.config else None
        request = EvalRequest(
            dataset=args.dataset,
            checkpoint=args.checkpoint,
            data_root=args.data_root,
            workdir=args.workdir or f"eval_out/{args.dataset}",
            max_pairs=args.max_pairs,
            metrics_mode=args.metrics_mode,
            batch_size=args.batch_size,
            dataset_options=dataset_options(args),
            unscorable=args.unscorable,
            method_name=args.method_name,
            metrics=tuple(args.metrics),
            solver=None
            if args.solver is None
            else SolverSettings(official=args.solver == "official"),
        )
        summary = evaluate(request, config=config)
    except (FileNotFoundError, ValueError, CheckpointError) as err:
        return bad_input(err)
    print(open(f"{request.workdir}/report.md").read())
    print(f"reports written to {request.workdir}: {len(summary['files'])} files")
    return EXIT_OK


def entry_point() -> None:
    """The `o2a-eval` / `python eval.py` entry point (huge pages on the CPU backend)."""
    run_main(main, huge_pages=True)


if __name__ == "__main__":
    entry_point()
