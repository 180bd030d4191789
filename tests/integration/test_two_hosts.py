"""Two hosts for real: a robot host and a model host, network namespaces joined by one veth pair.

The robot host (192.0.2.1) runs the twin agent; the model host (192.0.2.2) runs the orchestrator, whose agent link
listens on 192.0.2.2 and whose panel listens on its loopback, and the three model servers (oracle Brain, scripted
Cerebellum, oracle Critic) on its loopback. Every gRPC link is mutual TLS with certificates made by `trisystem certs`.
A twin episode succeeds across the hosts; an agent without a certificate, and one with a certificate for another
robot id, are refused, and the orchestrator logs and counts each refusal. The namespaces have no other interface
than loopback and the veth pair, no route beyond 192.0.2.0/24, and the open connections join only those addresses.
Both namespaces are removed when the module ends, also on failure. Needs root and iproute2 (else skipped).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROBOT_IP, MODEL_IP = "192.0.2.1", "192.0.2.2"  # the documentation range (RFC 5737): never routed anywhere
ALLOWED = {ROBOT_IP, MODEL_IP, "127.0.0.1"}
LINK, HTTP = 8701, 8700
SERVERS = {"brain": (8711, "oracle"), "cerebellum": (8712, "scripted"), "critic": (8713, "oracle")}
ROBOT_ID = "twin-0"
CLI = [sys.executable, "-m", "trisystem.cli"]


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _skip_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed (apt-get install iproute2)"
    probe = f"tri-probe-{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"cannot create a network namespace here: {made.stderr.strip()}"
    _ip("netns", "delete", probe)
    return None


@dataclass
class Hosts:
    """The two namespaces, the processes started in them, and where their logs go."""

    robot: str
    model: str
    logs: Path
    token: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def env(self) -> dict[str, str]:
        return {**os.environ, "TRISYSTEM_TOKEN": self.token, "TRISYSTEM_HOME": str(self.logs)}

    def start(self, ns: str, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        """Start ``argv`` in namespace ``ns``, its output in ``<logs>/<name>.log``."""
        with (self.logs / f"{name}.log").open("ab") as log:
            proc = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=self.env(), cwd=self.logs)
        self.processes.append(proc)
        return proc

    def run(self, ns: str, argv: list[str], timeout: float = 30) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in namespace ``ns`` to its end."""
        return subprocess.run(["ip", "netns", "exec", ns, *argv], capture_output=True, text=True, env=self.env(),
                              cwd=self.logs, timeout=timeout)

    def model_get(self, path: str) -> str:
        """GET ``path`` of the orchestrator's HTTP server, from inside the model host (it listens on loopback)."""
        code = (f"import urllib.request; print(urllib.request.urlopen('http://127.0.0.1:{HTTP}{path}', timeout=2)"
                ".read().decode())")
        out = self.run(self.model, [sys.executable, "-c", code])
        return out.stdout if out.returncode == 0 else ""

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    @staticmethod
    def stop(proc: subprocess.Popen[bytes]) -> None:
        """SIGTERM, then SIGKILL after 10 s."""
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def wait_for(condition: Callable[[], bool], what: str, timeout: float = 90.0) -> None:
    """Poll ``condition`` every 0.5 s for at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"not within {timeout:.0f} s: {what}"
        time.sleep(0.5)


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hosts]:
    """The namespaces and the veth pair; on the way out every process is stopped and both namespaces removed."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    tag = os.getpid()
    robot, model = f"tri-robot-{tag}", f"tri-model-{tag}"
    veth_robot, veth_model = f"trv-r{tag}"[:15], f"trv-m{tag}"[:15]
    out = Hosts(robot, model, tmp_path_factory.mktemp("two-hosts"))
    created: list[str] = []
    try:
        for ns in (robot, model):
            assert _ip("netns", "add", ns).returncode == 0
            created.append(ns)
            assert _ip("-n", ns, "link", "set", "lo", "up").returncode == 0
        made = _ip("link", "add", veth_robot, "netns", robot, "type", "veth", "peer", "name", veth_model,
                   "netns", model)
        assert made.returncode == 0, made.stderr
        for ns, dev, address in ((robot, veth_robot, ROBOT_IP), (model, veth_model, MODEL_IP)):
            # No IPv6 link-local address: the two IPv4 addresses are the only ones beside loopback.
            for args in (("link", "set", dev, "addrgenmode", "none"), ("addr", "add", f"{address}/24", "dev", dev),
                         ("link", "set", dev, "up")):
                done = _ip("-n", ns, *args)
                assert done.returncode == 0, f"ip -n {ns} {' '.join(args)}: {done.stderr}"
        yield out
    finally:
        for proc in out.processes:
            Hosts.stop(proc)
        for ns in created:
            _ip("netns", "delete", ns)


@pytest.fixture(scope="module")
def certs(hosts: Hosts) -> Path:
    """A CA, the model host's server certificates (the orchestrator's valid for 192.0.2.2), and the robots'."""
    d = hosts.logs / "certs"
    commands = [["init"], ["issue", "server", "orchestrator", "--ip", MODEL_IP],
                *[["issue", "server", name] for name in SERVERS], ["issue", "robot", ROBOT_ID],
                ["issue", "robot", "twin-9"]]
    for command in commands:
        made = subprocess.run([*CLI, "certs", *command, "--dir", str(d)], capture_output=True, text=True, timeout=60)
        assert made.returncode == 0, made.stderr
    return d


def tls(certs: Path, name: str | None, *, mutual: bool = False) -> list[str]:
    flags = ["--tls-ca", str(certs / "ca.pem")]
    if name is not None:
        flags += ["--tls-cert", str(certs / f"{name}.pem"), "--tls-key", str(certs / f"{name}.key")]
    return [*flags, "--tls-mutual"] if mutual else flags


@pytest.fixture(scope="module")
def model_host(hosts: Hosts, certs: Path) -> Hosts:
    """The three servers and the orchestrator running on the model host, healthy."""
    for name, (port, backend) in SERVERS.items():
        hosts.start(hosts.model, name, [*CLI, "serve", name, "--backend", backend, "--host", "127.0.0.1", "--port",
                                        str(port), *tls(certs, name, mutual=True)])
    endpoints = [arg for name, (port, _) in SERVERS.items() for arg in (f"--{name}", f"127.0.0.1:{port}")]
    hosts.start(hosts.model, "orchestrator", [*CLI, "orchestrator", "--host", MODEL_IP, "--http-host", "127.0.0.1",
                                              "--link-port", str(LINK), "--http-port", str(HTTP), *endpoints,
                                              *tls(certs, "orchestrator", mutual=True)])
    probe = ("from pathlib import Path; from trisystem.launcher import grpc_serving; from trisystem.tls import "
             f"TLSConfig; t = TLSConfig.in_directory(Path({str(certs)!r}), 'orchestrator'); "
             f"print(all(grpc_serving('127.0.0.1:' + str(p), tls=t) for p in {[p for p, _ in SERVERS.values()]}))")

    def healthy() -> bool:
        assert all(p.poll() is None for p in hosts.processes), {n: hosts.log(n)[-2000:] for n in SERVERS}
        return hosts.run(hosts.model, [sys.executable, "-c", probe]).stdout.strip() == "True" and bool(
            hosts.model_get("/api/health"))

    wait_for(healthy, "the model servers SERVING and the orchestrator answering", timeout=180)
    return hosts


def refusals(hosts: Hosts, reason: str) -> float:
    pattern = rf'^trisystem_tls_refused_total{{link="agent",reason="{reason}"}} (\S+)$'
    found = re.search(pattern, hosts.model_get("/metrics"), re.MULTILINE)
    return float(found.group(1)) if found else 0.0


def robots(hosts: Hosts) -> list[dict[str, object]]:
    raw = hosts.model_get("/api/robots")
    return json.loads(raw) if raw else []


def agent(hosts: Hosts, certs: Path, name: str, cert: str | None) -> subprocess.Popen[bytes]:
    return hosts.start(hosts.robot, name, [*CLI, "agent", "--robot", "twin", "--robot-id", ROBOT_ID,
                                           "--orchestrator", f"{MODEL_IP}:{LINK}", "-v", *tls(certs, cert)])


def connections(hosts: Hosts, ns: str) -> list[tuple[str, str]]:
    """(local, peer) of every established TCP connection in ``ns``."""
    out = hosts.run(ns, ["ss", "-Htn", "state", "established"]).stdout
    return [(cols[-2], cols[-1]) for cols in (line.split() for line in out.splitlines()) if len(cols) >= 4]


def address_of(endpoint: str) -> str:
    """The address of ``ss``'s ``addr:port``, IPv4-mapped IPv6 (gRPC's dual-stack sockets) as IPv4."""
    return endpoint.rsplit(":", 1)[0].strip("[]").removeprefix("::ffff:")


def test_the_hosts_reach_only_each_other(hosts: Hosts) -> None:
    for ns, mine in ((hosts.robot, ROBOT_IP), (hosts.model, MODEL_IP)):
        addresses = hosts.run(ns, ["ip", "-o", "addr", "show"]).stdout
        assert set(re.findall(r"inet6? (\S+)/", addresses)) == {"127.0.0.1", "::1", mine}, addresses
        routes = hosts.run(ns, ["ip", "route", "show"]).stdout.strip().splitlines()
        assert len(routes) == 1 and routes[0].startswith("192.0.2.0/24 dev "), routes


def test_agents_without_their_robots_certificate_are_refused(model_host: Hosts, certs: Path) -> None:
    for name, cert, reason in (("agent-no-cert", None, "no_certificate"),
                               ("agent-twin-9", "twin-9", "robot_id_mismatch")):
        before = refusals(model_host, reason)
        proc = agent(model_host, certs, name, cert)
        try:
            wait_for(lambda r=reason, b=before: refusals(model_host, r) > b, f"{name}: a {reason} refusal counted")
            assert robots(model_host) == []
        finally:
            Hosts.stop(proc)
        line = [s for s in model_host.log("orchestrator").splitlines() if f"({reason})" in s][-1]
        assert f"agent link refused {ROBOT_IP}:" in line, line
    assert "PERMISSION_DENIED" in model_host.log("agent-twin-9") and "'twin-9'" in model_host.log("agent-twin-9")


def test_a_twin_episode_succeeds_across_the_hosts_over_mutual_tls(model_host: Hosts, certs: Path) -> None:
    refused_before = {r: refusals(model_host, r) for r in ("plaintext", "no_certificate", "robot_id_mismatch")}
    agent(model_host, certs, "agent", ROBOT_ID)
    wait_for(lambda: any(r["id"] == ROBOT_ID for r in robots(model_host)), f"{ROBOT_ID} connected", timeout=120)
    (robot,) = robots(model_host)
    assert str(robot["peer"]).startswith(f"{ROBOT_IP}:")

    result = model_host.logs / "episode.json"
    run = model_host.run(model_host.model, [*CLI, "run", "--http-port", str(HTTP), "--robot-id", ROBOT_ID,
                                            "--scenario", "ordered", "--mode", "tri", "--seed", "0", "--time-limit",
                                            "150", "--json", str(result)], timeout=300)
    status = json.loads(result.read_text()) if result.exists() else {}
    assert run.returncode == 0, f"{status.get('state')} {status.get('reason')}\n{run.stdout[-3000:]}{run.stderr}"
    assert status["state"] == "succeeded" and status["twin_success"] is True

    robot_side = connections(model_host, model_host.robot)
    assert robot_side and all(address_of(peer) == MODEL_IP and peer.endswith(f":{LINK}")
                              for _, peer in robot_side), robot_side
    model_side = connections(model_host, model_host.model)
    assert all({address_of(local), address_of(peer)} <= ALLOWED for local, peer in model_side), model_side
    assert any(address_of(local) == MODEL_IP and local.endswith(f":{LINK}") and address_of(peer) == ROBOT_IP
               for local, peer in model_side), model_side
    for port, _ in SERVERS.values():  # the orchestrator's TLS links to the servers stay on the model host
        assert any(address_of(peer) == "127.0.0.1" and peer.endswith(f":{port}") for _, peer in model_side), (
            port, model_side)
    assert {r: refusals(model_host, r) for r in refused_before} == refused_before
    assert "Traceback" not in model_host.log("agent") + model_host.log("orchestrator")
