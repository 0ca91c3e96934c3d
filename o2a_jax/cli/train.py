"""Train One2Any: flags -> config -> o2a_jax.train.loop.train.

Usage (`python train.py` or `o2a-train`):
  python train.py [--config configs/<name>] [--set key=value ...] [--workdir DIR] [--resume [PATH]]
                  [--init-from CKPT] [--profile STEPS]
                  [--coordinator HOST:PORT --num-processes N --process-id I]

With no arguments it trains configs/tiny on the embedded synthetic pairs into ./workdir/tiny.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from o2a_jax import host_memory
from o2a_jax.checkpoint import CheckpointError
from o2a_jax.command import EXIT_OK, bad_input, run_main, setup_logging
from o2a_jax.config import ConfigError, add_override_flag, apply_overrides
from o2a_jax.experiment import load_experiment

log = logging.getLogger("o2a_jax.train")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_run_flags(p)
    _add_process_flags(p)
    p.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING"], help="logging level"
    )
    return p


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    """What to train, where, and from which state."""
    p.add_argument(
        "--config",
        default="configs/tiny",
        help="config module: a path like configs/tiny[.py] or a name in configs/; it "
        "defines get_config() -> ExperimentConfig",
    )
    add_override_flag(p, "train.steps=100 or model.dtype=bfloat16")
    p.add_argument(
        "--workdir",
        default=None,
        help="run directory for checkpoints, metrics.jsonl, tb/, config.json "
        "(default: ./workdir/<config name>)",
    )
    p.add_argument(
        "--resume",
        nargs="?",
        const="",
        default=None,
        metavar="PATH",
        help="continue a run: the workdir's own latest checkpoint (required to exist "
        "when PATH is omitted), else the checkpoint directory PATH. A workdir with "
        "checkpoints always resumes from them",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="CKPT",
        help="initialise weights from a converted SD-1.5 / One2Any checkpoint "
        "(o2a_jax.convert); ignored when a checkpoint to resume exists",
    )
    p.add_argument(
        "--profile",
        type=int,
        default=None,
        metavar="STEPS",
        help="write a JAX profiler trace of STEPS steps after the first into "
        "<workdir>/profile (default: train.profile_steps)",
    )


def _add_process_flags(p: argparse.ArgumentParser) -> None:
    """Multi-process runs (jax.distributed), defaults from the JAX_* environment."""
    p.add_argument(
        "--coordinator",
        default=os.environ.get("JAX_COORDINATOR_ADDRESS"),
        metavar="HOST:PORT",
        help="multi-process: coordinator address (env JAX_COORDINATOR_ADDRESS)",
    )
    p.add_argument(
        "--num-processes",
        type=int,
        default=_env_int("JAX_NUM_PROCESSES"),
        help="multi-process: number of processes (env JAX_NUM_PROCESSES)",
    )
    p.add_argument(
        "--process-id",
        type=int,
        default=_env_int("JAX_PROCESS_ID"),
        help="multi-process: this process's index (env JAX_PROCESS_ID)",
    )
    p.add_argument(
        "--init-timeout",
        type=int,
        default=60,
        metavar="SECONDS",
        help="multi-process: jax.distributed initialization timeout",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=20,
        metavar="SECONDS",
        help="multi-process: seconds without a peer heartbeat before aborting",
    )


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return int(value) if value else None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        name, cfg = load_experiment(args.config)
        cfg = apply_overrides(cfg, args.overrides)
    except ConfigError as err:
        return bad_input(err, "config error")

    log.info("%s", host_memory.describe())
    import jax  # after flags: distributed init must precede any device query

    if args.coordinator or args.num_processes:
        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
            initialization_timeout=args.init_timeout,
            heartbeat_timeout_seconds=args.heartbeat_timeout,
        )
    try:
        cfg.train.check_devices(jax.device_count())
    except ConfigError as err:
        return bad_input(err, "config error")

    from o2a_jax.train.loop import TrainingDiverged, train

    workdir = args.workdir or str(Path("workdir") / name)
    try:
        summary = train(
            cfg,
            workdir,
            resume=args.resume is not None,
            resume_from=args.resume or None,
            init_from=args.init_from,
            profile_steps=args.profile,
        )
    except TrainingDiverged as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 3
    except (FileNotFoundError, ValueError, CheckpointError) as err:  # data, init, checkpoint
        return bad_input(err)
    log.info("done: step %d (%s) in %s", summary["final_step"], summary["origin"], workdir)
    return EXIT_OK


def entry_point() -> None:
    """The `o2a-train` / `python train.py` entry point (huge pages on the CPU backend)."""
    run_main(main, huge_pages=True)


if __name__ == "__main__":
    entry_point()
