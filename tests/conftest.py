"""Suite-wide settings and fixtures.

MuJoCo must render headless before anything imports it. ``panel`` is the real five-process stack
(``trisystem.launcher.Stack``: oracle Brain, scripted Cerebellum, oracle Critic, orchestrator, twin agent) on
free loopback ports, shared by the control-panel, browser and observability tests. ``pki`` is a certificate
authority with the certificates of the secured-link tests (``trisystem certs``).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import secrets  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, ClassVar  # noqa: E402

import pytest  # noqa: E402

from trisystem.tls import TLSConfig  # noqa: E402


@dataclass(frozen=True)
class Panel:
    """A running stack as the panel's tests see it."""

    url: str
    token: str
    robot: str
    stack: Any  # trisystem.launcher.Stack

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


@pytest.fixture(scope="module")
def panel(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Panel]:
    from trisystem.launcher import Stack, StackConfig, free_ports

    brain, cerebellum, critic, http, link = free_ports(5, with_metrics=3)
    config = StackConfig(http_port=http, link_port=link, brain_port=brain, cerebellum_port=cerebellum,
                         critic_port=critic, critic_backend="oracle", home=tmp_path_factory.mktemp("panel-home"))
    token = secrets.token_urlsafe(24)
    stack = Stack(config, token)
    stack.start()
    try:
        stack.wait_ready(timeout=180)
        yield Panel(url=config.http_url, token=token, robot=config.robot_id, stack=stack)
    finally:
        stack.stop()


@pytest.fixture(scope="session")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    """A small twin recording (3 short Ordered episodes, faults 0.5) that the learned models' tests train on."""
    from trisystem import cli

    out = tmp_path_factory.mktemp("twin_recording") / "ds"
    assert cli.main(["twin", "collect", "--scenario", "ordered", "--episodes", "3", "--max-steps", "40",
                     "--faults", "0.5", "--out", str(out), "--no-progress"]) == 0
    return out


@dataclass(frozen=True)
class PKI:
    """A CA in ``dir`` with server certificates (orchestrator, brain, cerebellum, critic), robot certificates
    (``ROBOTS``) and a client certificate (operator); ``foreign`` is another CA with a robot certificate twin-0."""

    dir: Path
    foreign: Path
    ROBOTS: ClassVar[tuple[str, ...]] = ("twin-0", "twin-9", "itest-0")

    def server(self, name: str, mutual: bool = True) -> TLSConfig:
        """The ``TLSConfig`` of server ``name``."""
        return TLSConfig.in_directory(self.dir, name, mutual=mutual)

    def client(self, name: str) -> TLSConfig:
        """The ``TLSConfig`` of a client presenting certificate ``name`` (a robot id, a server, "operator")."""
        return TLSConfig.in_directory(self.dir, name)

    def anonymous(self) -> TLSConfig:
        """A TLS client with no certificate."""
        return TLSConfig(ca=self.dir / "ca.pem")

    def foreign_robot(self) -> TLSConfig:
        """A TLS client presenting robot twin-0's certificate from the other CA."""
        return TLSConfig(ca=self.dir / "ca.pem", cert=self.foreign / "twin-0.pem", key=self.foreign / "twin-0.key")


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> PKI:
    from trisystem import certs

    root = tmp_path_factory.mktemp("pki")
    out = PKI(root / "ca", root / "foreign")
    certs.init_ca(out.dir)
    for name in ("orchestrator", "brain", "cerebellum", "critic"):
        certs.issue(out.dir, "server", name)
    for robot in PKI.ROBOTS:
        certs.issue(out.dir, "robot", robot)
    certs.issue(out.dir, "client", "operator")
    certs.init_ca(out.foreign, name="another CA")
    certs.issue(out.foreign, "robot", "twin-0")
    return out
