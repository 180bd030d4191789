"""``trisystem bench``: runs every part's benchmarks and keeps their figures as JSON.

``PARTS`` names each benchmark's module; each has ``run() -> dict`` that prints its figures as it goes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import time
from pathlib import Path

from trisystem.jsonable import json_safe

PARTS: dict[str, str] = {
    "twin": "robot_agent.twin.bench",
    "scheduler": "orchestrator.bench",
    "services": "services.common.bench",
    "transport": "trisystem.bench.runtime",
    "cerebellum": "services.cerebellum.flow.bench",
    "brain": "services.brain.learned.bench",
}


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Arguments of ``trisystem bench``."""
    parser.add_argument("--only", choices=sorted(PARTS), action="append", help="run only these parts")
    parser.add_argument("--json", type=Path, default=Path("bench/results/latest.json"), help="where to write")
    parser.set_defaults(func=_main)



def _main(args: argparse.Namespace) -> int:
    results: dict[str, object] = {
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    for part in args.only or list(PARTS):
        print(f"== {part} ==", flush=True)
        results[part] = importlib.import_module(PARTS[part]).run()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(json_safe(results), indent=2) + "\n")
    print(f"figures written to {args.json}")
    return 0
