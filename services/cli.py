"""``trisystem serve {brain,cerebellum,critic}``: run one model server in the foreground until SIGTERM/SIGINT;
``trisystem serve openpi-compat``: a flow checkpoint behind openpi's websocket protocol.

    trisystem serve critic --backend oracle --port 8713 --option task=arrange_tableware
    trisystem serve openpi-compat --checkpoint models/cerebellum/flow --port 8000
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from services.common.server import SERVICES, ServerConfig, run, service_definition
from trisystem import tls
from trisystem.views import CAMERAS


def parse_options(items: list[str]) -> dict[str, str]:
    """``["k=v", ...]`` -> ``{"k": "v"}``; ``ValueError`` naming a malformed item."""
    options: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--option {item!r}: expected key=value")
        options[key.strip()] = value
    return options


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``serve`` subcommands to the ``trisystem serve`` parser."""
    sub = parser.add_subparsers(dest="service", metavar="SERVICE")
    for service in SERVICES:
        definition = service_definition(service)  # light: grpc stubs and the backend interface, no model code
        backend, port = definition.default_backend, definition.default_port
        p = sub.add_parser(service, help=f"run the {service} model server",
                           description=f"Run the {service} model server until SIGTERM or SIGINT.")
        p.add_argument("--backend", default=backend,
                       help=f"backend name from the {service} registry, or module:Class (default {backend})")
        p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
        p.add_argument("--port", type=int, default=port, help=f"gRPC port (default {port}; 0 picks a free one)")
        p.add_argument("--metrics-port", type=int, default=None,
                       help="Prometheus /metrics port (default port + 1000; 0 picks a free one)")
        p.add_argument("--no-metrics", action="store_true", help="do not serve /metrics")
        p.add_argument("--robot-cameras", default=",".join(CAMERAS),
                       help="comma-separated cameras the robot may send (default %(default)s)")
        p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                       help="backend option, repeatable (e.g. arm_explicit=true, checkpoint=DIR)")
        p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
        tls.add_arguments(p, server=True)
        p.set_defaults(func=_serve)
    p = sub.add_parser("openpi-compat", help="serve a flow checkpoint over openpi's websocket protocol",
                       description="Serve a flow checkpoint to openpi clients until SIGTERM or SIGINT.")
    p.add_argument("--checkpoint", required=True, help="a flow checkpoint directory (trisystem cerebellum train)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=_serve_openpi)


def _serve(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        options = parse_options(args.option)
        cameras = tuple(c.strip() for c in args.robot_cameras.split(",") if c.strip())
        if not cameras:
            raise ValueError("--robot-cameras names no camera")
        config = ServerConfig(host=args.host, port=args.port, metrics_port=args.metrics_port,
                              metrics=not args.no_metrics, robot_cameras=cameras,
                              tls=tls.from_args(args, server=True))
        code = run(args.service, args.backend, options, config)
    except (ValueError, OSError) as e:
        print(f"trisystem serve {args.service}: {e}", file=sys.stderr)
        return 2
    # The server has stopped cleanly. Interpreter finalization with mujoco/torch/grpc loaded takes ~0.5 s on a
    # busy host, half the SIGTERM budget, and does nothing a stopped server needs: flush and leave now.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _serve_openpi(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    from pathlib import Path

    import torch

    from services.cerebellum.openpi_compat import serve

    logging.basicConfig(level="INFO", stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await serve(Path(args.checkpoint), args.host, args.port, stop=stop)

    try:
        asyncio.run(main())
    except (ValueError, OSError) as e:
        print(f"trisystem serve openpi-compat: {e}", file=sys.stderr)
        return 2
    return 0
