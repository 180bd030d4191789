"""The ``trisystem`` console script: one group per part of the project.

Each group lives in its own module with ``register(parser)`` filling an ``argparse`` parser whose
``func`` default runs the command. Groups are imported only when invoked, so ``trisystem twin ...``
never pays for importing torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
GROUPS: dict[str, tuple[str, str]] = {
    "up": ("trisystem.run", "start the whole stack on loopback (no Docker) and wait for health"),
    "run": ("trisystem.run", "run one episode on the twin and write runs/<id>/"),
    "twin": ("robot_agent.twin.cli", "the MuJoCo twin: expert evaluation, data collection, rendering"),
    "serve": ("services.cli", "run one model server: brain, cerebellum or critic"),
    "orchestrator": ("orchestrator.cli", "run the orchestrator service (agent link, scheduling, panel)"),
    "agent": ("robot_agent.cli", "run the robot agent (twin or hardware)"),
    "brain": ("services.brain.cli", "train, evaluate and export the learned Brain"),
    "critic": ("trisystem.evaluation.critic", "train, evaluate, calibrate, export the Critic; its closed loop"),
    "cerebellum": ("trisystem.evaluation.cerebellum", "train, evaluate in closed loop, export the learned Cerebellum"),
    "annotate": ("annotation.cli", "automated subtask annotation: train retrieval, annotate, evaluate"),
    "eval": ("trisystem.evaluation.cli", "closed-loop evaluation through the stack, scored from the twin"),
    "bench": ("trisystem.bench", "run the benchmarks and write their figures"),
    "certs": ("trisystem.certs", "a certificate authority and the certificates of the TLS links"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trisystem", description="Tri-System VLA runtime")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in GROUPS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``trisystem`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in GROUPS:
        parser = _top_parser()
        if argv and argv[0] not in ("-h", "--help"):
            parser.error(f"unknown command {argv[0]!r}; choose from {', '.join(GROUPS)}")
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module = importlib.import_module(GROUPS[name][0])
    parser = argparse.ArgumentParser(prog=f"trisystem {name}", description=GROUPS[name][1])
    module.register(parser, name)
    args = parser.parse_args(argv[1:])
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
