"""``trisystem agent``: run the robot agent against an orchestrator until Ctrl-C or SIGTERM.

``--robot twin`` drives the MuJoCo twin; a hardware driver registers its name in ``ROBOTS`` (see
``robot_agent/robot.py`` for where it lives).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
from pathlib import Path

from robot_agent.agent import Agent, AgentConfig
from robot_agent.link import LinkConfig
from robot_agent.robot import Robot
from trisystem import defaults, tls

# robot kind -> "module:factory", the factory taking no arguments; imported only when chosen
ROBOTS: dict[str, str] = {"twin": "robot_agent.twin.robot:TwinRobot"}


def make_robot(kind: str) -> Robot:
    """Build the robot named ``kind``; ``ValueError`` listing the known kinds."""
    if kind not in ROBOTS:
        raise ValueError(f"unknown robot {kind!r}; known: {sorted(ROBOTS)}")
    module, _, name = ROBOTS[kind].partition(":")
    return getattr(importlib.import_module(module), name)()


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Fill the ``agent`` command's parser."""
    parser.add_argument("--robot", default="twin", choices=sorted(ROBOTS), help="which robot to drive")
    parser.add_argument("--orchestrator", default=defaults.address(defaults.LINK_PORT),
                        help="host:port of the agent link")
    parser.add_argument("--robot-id", default=defaults.ROBOT_ID)
    parser.add_argument("--capture-hz", type=float, default=20.0, help="upper bound of the camera upload rate")
    parser.add_argument("--jpeg-quality", type=int, default=None,
                        help="send JPEG frames of this quality instead of raw (for links between hosts)")
    parser.add_argument("--log", type=Path, default=None, help="write every executed tick as JSON lines here")
    parser.add_argument("--clock", default="wall", choices=("wall", "sim"),
                        help="wall: the control rate in real time; sim: a tick runs only when the orchestrator says "
                        "so (lockstep, for evaluation on the twin)")
    parser.add_argument("--metrics-port", type=int, default=None,
                        help="serve the agent's Prometheus /metrics (refused chunks, limited actions) on this port")
    parser.add_argument("--metrics-host", default="127.0.0.1", help="address of the /metrics endpoint")
    parser.add_argument("-v", "--verbose", action="store_true")
    tls.add_arguments(parser, server=False)
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s agent %(levelname)s %(message)s")
    try:
        link = LinkConfig(target=args.orchestrator, tls=tls.from_args(args, server=False))
    except ValueError as e:
        print(f"trisystem agent: {e}", file=sys.stderr)
        return 2
    robot = make_robot(args.robot)
    config = AgentConfig(robot_id=args.robot_id, robot_kind=args.robot, link=link, capture_hz=args.capture_hz,
                         jpeg_quality=args.jpeg_quality, log_path=args.log, lockstep=args.clock == "sim",
                         metrics_host=args.metrics_host, metrics_port=args.metrics_port)
    agent = Agent(robot, config)

    def _shutdown(signum: int, frame: object) -> None:
        agent.request_stop()

    signal.signal(signal.SIGTERM, _shutdown)
    signal.signal(signal.SIGINT, _shutdown)
    agent.start()
    print(f"agent {args.robot_id} ({args.robot}) dialing {args.orchestrator} ({tls.describe(link.tls)})", flush=True)
    try:
        agent.wait()
    finally:
        agent.stop()
        robot.close()
    return 0
