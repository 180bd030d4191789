"""``trisystem orchestrator``: the AgentLink gRPC server and the HTTP server (panel, REST, /metrics) in one loop.

``--tls-*`` secure the agent link and the calls to the model servers (``trisystem.tls``); ``--https-cert`` /
``--https-key`` serve the panel over HTTPS, with the bearer token as over HTTP.

SIGTERM or SIGINT stops it gracefully: running tasks end as ``stopped`` (the robots hold), then the servers close.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import uvicorn

from orchestrator.clients import Deadlines, Endpoints
from orchestrator.http import create_app
from orchestrator.scheduler import SchedulerConfig
from orchestrator.service import Orchestrator, OrchestratorConfig
from orchestrator.session_config import CHARGES, SessionConfig
from trisystem import defaults, tls
from trisystem.progress import N_STAG, TAU_SUCC

log = logging.getLogger("trisystem.orchestrator")
HTTPS_ENV = {"cert": "TRISYSTEM_HTTPS_CERT", "key": "TRISYSTEM_HTTPS_KEY"}


# The integer settings of Algorithm 1's extensions (SchedulerConfig fields), each an option of the same name.
EXTENSIONS = {
    "rearm_ticks": "ticks a fired trigger is held while its condition persists (0: fire on every tick, as Algorithm 1 "
                   "does)",
    "aci_confirm": "<aci> ticks among the last --aci-window before the accident trigger fires (1: on the first, as "
                   "Algorithm 1 does)",
    "aci_window": "critic ticks over which --aci-confirm counts",
    "aci_rearm": "critic ticks in a row without <aci> that re-arm an accident trigger held by --rearm-ticks (1: the "
                 "first such tick)",
    "settle_ticks": "critic ticks after each Brain answer on which a completion does not fire yet (0: from the first, "
                    "as Algorithm 1 does)",
}


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Arguments of ``trisystem orchestrator``."""
    parser.add_argument("--host", default="127.0.0.1", help="address both servers bind (default loopback)")
    parser.add_argument("--http-host", default=None,
                        help="address the HTTP server binds instead of --host (e.g. the panel on loopback only)")
    parser.add_argument("--link-port", type=int, default=defaults.LINK_PORT, help="AgentLink gRPC port")
    parser.add_argument("--http-port", type=int, default=defaults.HTTP_PORT, help="panel, REST API and /metrics")
    parser.add_argument("--https-cert", type=Path, default=tls.env_path(HTTPS_ENV["cert"]),
                        help=f"serve the panel over HTTPS with this certificate (PEM; ${HTTPS_ENV['cert']})")
    parser.add_argument("--https-key", type=Path, default=tls.env_path(HTTPS_ENV["key"]),
                        help=f"the HTTPS certificate's private key (${HTTPS_ENV['key']})")
    parser.add_argument("--brain", default=defaults.address(defaults.BRAIN_PORT), help="Brain server address")
    parser.add_argument("--cerebellum", default=defaults.address(defaults.CEREBELLUM_PORT),
                        help="Cerebellum server address")
    parser.add_argument("--critic", default=defaults.address(defaults.CRITIC_PORT), help="Critic server address")
    parser.add_argument("--tau-succ", type=float, default=TAU_SUCC, help="completion threshold on V_t")
    parser.add_argument("--n-stag", type=int, default=N_STAG, help="stagnation limit, critic ticks")
    for name, help_text in EXTENSIONS.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(SchedulerConfig, name),
                            help=help_text)
    parser.add_argument("--thresholds", type=Path, default=None,
                        help='JSON {"tau_succ": {subtask: value}, "n_stag": {subtask: ticks}} (e.g. a calibration)')
    parser.add_argument("--time-limit", type=float, default=SessionConfig.time_limit_s,
                        help="default episode time limit, seconds")
    parser.add_argument("--critic-hz", type=float, default=SessionConfig.critic_hz, help="critic loop's top rate")
    parser.add_argument("--low-water", type=int, default=SessionConfig.low_water,
                        help="request a chunk when the agent holds fewer actions")
    parser.add_argument("--horizon", type=int, default=0, help="chunk length H (0: the Cerebellum's default)")
    parser.add_argument("--critic-every", type=int, default=SessionConfig.critic_every,
                        help="simulated clock (lockstep agents): the Critic judges every n-th control tick's frame")
    parser.add_argument("--charge", default=SessionConfig.charge, choices=CHARGES,
                        help="simulated clock: ticks a Brain or Cerebellum answer costs: zero, or its measured model "
                        "time (the trace then depends on the machine's load)")
    parser.add_argument("--end-after-success", type=float, default=None, metavar="S",
                        help="evaluation only: end an episode once the twin has shown the task done for S seconds "
                        "of its time (off by default)")
    parser.add_argument("--plan-deadline", type=float, default=Deadlines.plan, help="Brain.Plan deadline, s")
    parser.add_argument("--act-deadline", type=float, default=Deadlines.act, help="Cerebellum.Act deadline, s")
    parser.add_argument("--evaluate-deadline", type=float, default=Deadlines.evaluate,
                        help="Critic.Evaluate deadline, s")
    parser.add_argument("--link-silence", type=float, default=OrchestratorConfig.link_silence_s,
                        help="seconds a robot's stream may stay silent before another agent with its id may replace "
                        "it (until then a second agent with that id is refused)")
    parser.add_argument("--no-report", action="store_true",
                        help="write only trace.jsonl and summary.json (no head video, no timeline PNG)")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    tls.add_arguments(parser, server=True)
    parser.set_defaults(func=_main)


@dataclass(frozen=True)
class HTTPSConfig:
    """The panel's HTTPS certificate and key (uvicorn's ``ssl_certfile`` / ``ssl_keyfile``)."""

    cert: Path
    key: Path


def https_from_args(args: argparse.Namespace) -> HTTPSConfig | None:
    """``--https-cert`` / ``--https-key``, both or neither, as files that exist; ``ValueError``."""
    if args.https_cert is None and args.https_key is None:
        return None
    if args.https_cert is None or args.https_key is None:
        raise ValueError("--https-cert and --https-key go together")
    for flag, path in (("--https-cert", args.https_cert), ("--https-key", args.https_key)):
        if not path.is_file():
            raise ValueError(f"{flag} {path}: not found")
    return HTTPSConfig(args.https_cert, args.https_key)


def config_from_args(args: argparse.Namespace) -> OrchestratorConfig:
    """The orchestrator's configuration from the command line; ``ValueError`` for bad values."""
    tau_by: dict[str, float] = {}
    n_by: dict[str, int] = {}
    if args.thresholds is not None:
        raw = json.loads(args.thresholds.read_text())
        if not isinstance(raw, dict):
            raise ValueError(f"{args.thresholds}: expected a JSON object")
        tau_by = {str(k): float(v) for k, v in raw.get("tau_succ", {}).items()}
        n_by = {str(k): int(v) for k, v in raw.get("n_stag", {}).items()}
    return OrchestratorConfig(
        endpoints=Endpoints(brain=args.brain, cerebellum=args.cerebellum, critic=args.critic),
        deadlines=Deadlines(plan=args.plan_deadline, act=args.act_deadline, evaluate=args.evaluate_deadline),
        scheduler=SchedulerConfig(tau_succ=args.tau_succ, n_stag=args.n_stag, tau_succ_by_subtask=tau_by,
                                  n_stag_by_subtask=n_by, **{name: getattr(args, name) for name in EXTENSIONS}),
        session=SessionConfig(time_limit_s=args.time_limit, critic_hz=args.critic_hz, low_water=args.low_water,
                              horizon=args.horizon, critic_every=args.critic_every, charge=args.charge,
                              end_after_success_s=args.end_after_success),
        reports=not args.no_report, link_silence_s=args.link_silence,
        tls=tls.from_args(args, server=True),
    )


async def serve(config: OrchestratorConfig, host: str, link_port: int, http_port: int,
                log_level: str = "info", *, http_host: str | None = None, https: HTTPSConfig | None = None) -> None:
    """Run both servers until SIGTERM / SIGINT, then stop gracefully. The HTTP server binds ``http_host`` (default
    ``host``), over HTTPS with ``https``."""
    orch = Orchestrator(config)
    bound = await orch.start(host, link_port)
    http_host = http_host or host
    # A bounded graceful shutdown: an open server-sent-events stream would otherwise hold SIGTERM until its task ends.
    server = uvicorn.Server(uvicorn.Config(create_app(orch), host=http_host, port=http_port, log_level=log_level,
                                           lifespan="off", timeout_graceful_shutdown=1,
                                           ssl_certfile=https.cert if https else None,
                                           ssl_keyfile=https.key if https else None))
    loop = asyncio.get_running_loop()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        # uvicorn handles the signal while it serves and re-raises it afterwards; either way: exit.
        loop.call_soon_threadsafe(setattr, server, "should_exit", True)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    log.info("orchestrator: AgentLink on %s:%d (%s), %s on %s:%d", host, bound, tls.describe(config.tls),
             "HTTPS" if https else "HTTP", http_host, http_port)
    try:
        await server.serve()
    finally:
        await orch.shutdown()


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
        https = https_from_args(args)
    except (ValueError, OSError) as e:
        log.error("bad configuration: %s", e)
        return 2
    asyncio.run(serve(config, args.host, args.link_port, args.http_port, args.log_level, http_host=args.http_host,
                      https=https))
    return 0
