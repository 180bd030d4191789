"""deploy/k8s/: the kustomizations render, every object is valid for Kubernetes 1.32 (kubernetes-validate's offline
schemas, strict: an unknown field fails), and the objects agree with each other and with the code: each Service
selects one workload and names its ports, every probe and scrape annotation dials a declared port, every Secret and
claim a pod uses is generated with the keys it reads, the ports are trisystem.defaults', mutual TLS is on for every
process, and the command lines are compose's, parsed by the project's own argparse parsers.

Rendering needs `kubectl kustomize` (kubectl on PATH; setup does not install it). Without it the rendered checks are
skipped with that reason; the whole objects among the raw files are validated either way (the overlay's patches are
fragments, checked only once rendered).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import re
import shutil
import subprocess
import tempfile
from argparse import ArgumentParser, Namespace
from pathlib import Path, PurePosixPath
from typing import Any

import kubernetes_validate
import pytest
import yaml

from orchestrator.api.auth import token_path
from orchestrator.cli import HTTPS_ENV
from services.cli import parse_options
from services.common.server import service_definition
from trisystem import defaults, tls
from trisystem.cli import GROUPS

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
KUSTOMIZATIONS = ("base", "overlays/gpu")
K8S_VERSION = "1.32.0"
MODEL_SERVERS = {"brain": defaults.BRAIN_PORT, "cerebellum": defaults.CEREBELLUM_PORT, "critic": defaults.CRITIC_PORT}
PROCESSES = (*MODEL_SERVERS, "orchestrator")
HEALTHCHECK = ("python", "/app/docker/healthcheck.py")  # the image holds the repository at /app
TWIN_ONLY_BACKENDS = {"oracle", "scripted", "faulty"}  # the twin's privileged truth, and a test double
PROBES = ("startupProbe", "readinessProbe", "livenessProbe")
# The variables a container may set: those the code reads. FILE_VARIABLES name files.
FILE_VARIABLES = (tls.ENV["ca"], tls.ENV["cert"], tls.ENV["key"], *HTTPS_ENV.values())
KNOWN_VARIABLES = (*FILE_VARIABLES, tls.ENV["mutual"], "TRISYSTEM_HOME")

Obj = dict[str, Any]


def validate(obj: Obj) -> None:
    try:
        kubernetes_validate.validate(obj, K8S_VERSION, strict=True)
    except kubernetes_validate.ValidationError as e:
        pytest.fail(f"{obj['kind']}/{obj['metadata']['name']}: {e.json_path}: {e.message}")


def kustomization(directory: Path) -> Obj:
    return yaml.safe_load((directory / "kustomization.yaml").read_text())


@pytest.mark.parametrize("name", KUSTOMIZATIONS)
def test_raw_resource_files_are_valid(name: str) -> None:
    directory = K8S / name
    files = [directory / r for r in kustomization(directory)["resources"] if (directory / r).is_file()]
    objects = [doc for f in files for doc in yaml.safe_load_all(f.read_text()) if doc]
    assert objects, f"{name} lists no resource file"
    for obj in objects:
        validate(obj)


# ---------------------------------------------------------------------------------------------------- rendering
def skip_secret_files(directory: str, names: list[str]) -> set[str]:
    # An operator's real token and keys stay where they are: the copy gets placeholders.
    return {n for n in names if n != ".gitignore"} if Path(directory).name == "secrets" else set()


@functools.cache
def render(name: str) -> tuple[Obj, ...]:
    """`kubectl kustomize` of a copy of deploy/k8s whose secretGenerator files are placeholders."""
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl not on PATH: `kubectl kustomize` and the checks of rendered objects skipped "
                    "(the raw resource files are still validated)")
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "k8s"
        shutil.copytree(K8S, tree, ignore=skip_secret_files)
        for each in KUSTOMIZATIONS:
            for generator in kustomization(tree / each).get("secretGenerator", []):
                for entry in generator.get("files", []):
                    path = tree / each / entry.rpartition("=")[2]
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text("placeholder, not a key\n")
        out = subprocess.run([kubectl, "kustomize", str(tree / name)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return tuple(doc for doc in yaml.safe_load_all(out.stdout) if doc)


@pytest.fixture(params=KUSTOMIZATIONS)
def rendered(request: pytest.FixtureRequest) -> tuple[Obj, ...]:
    return render(request.param)


def named(objects: tuple[Obj, ...], kind: str) -> dict[str, Obj]:
    return {o["metadata"]["name"]: o for o in objects if o["kind"] == kind}


def workloads(objects: tuple[Obj, ...]) -> dict[str, Obj]:
    return {**named(objects, "Deployment"), **named(objects, "StatefulSet")}


def container(workload: Obj) -> Obj:
    (only,) = workload["spec"]["template"]["spec"]["containers"]
    return only


def ports(c: Obj) -> dict[str | int, int]:
    """A container's declared ports, by name and by number."""
    return {key: p["containerPort"] for p in c["ports"] for key in (p["name"], p["containerPort"])}


def env(c: Obj) -> dict[str, str]:
    return {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}


def test_rendered_objects_are_valid_and_in_one_namespace(rendered: tuple[Obj, ...]) -> None:
    for obj in rendered:
        validate(obj)
    (namespace,) = named(rendered, "Namespace")
    for obj in rendered:
        if obj["kind"] != "Namespace":
            assert obj["metadata"].get("namespace") == namespace, f"{obj['kind']}/{obj['metadata']['name']}"
    assert set(workloads(rendered)) == set(PROCESSES)


def test_services_select_one_workload_and_name_its_ports(rendered: tuple[Obj, ...]) -> None:
    pods = workloads(rendered)
    for name, w in pods.items():
        labels = w["spec"]["template"]["metadata"]["labels"]
        assert w["spec"]["selector"]["matchLabels"].items() <= labels.items(), f"{name} selects not its own pods"
    services = named(rendered, "Service")
    for name, svc in services.items():
        selector = svc["spec"]["selector"].items()
        chosen = [w for w, o in pods.items() if selector <= o["spec"]["template"]["metadata"]["labels"].items()]
        assert len(chosen) == 1, f"Service {name} selects {chosen}"
        declared = ports(container(pods[chosen[0]]))
        for p in svc["spec"]["ports"]:
            assert p["targetPort"] in declared, f"Service {name} targets {p['targetPort']}, not a port of {chosen}"
    governing = services[pods["orchestrator"]["spec"]["serviceName"]]
    assert governing["spec"].get("clusterIP") == "None", "a StatefulSet's governing Service is headless"


def probe_port(probe: Obj, name: str) -> str | int:
    if "httpGet" in probe:
        return probe["httpGet"]["port"]
    command = probe.get("exec", {}).get("command", [])
    # The kubelet's own gRPC probe dials plaintext without a client certificate: a TLS gate refuses it.
    assert tuple(command[:2]) == HEALTHCHECK, f"{name}: a probe other than httpGet or docker/healthcheck.py"
    assert (ROOT / PurePosixPath(command[1]).relative_to("/app")).is_file()
    kind, target = command[2], command[3]
    assert kind == "grpc" and re.fullmatch(r"127\.0\.0\.1:\d+", target), f"{name}: {command}"
    return int(target.rpartition(":")[2])


def test_probes_and_scrapes_dial_declared_ports(rendered: tuple[Obj, ...]) -> None:
    for name, w in workloads(rendered).items():
        c = container(w)
        declared = ports(c)
        for kind in PROBES:
            if kind in c:
                assert probe_port(c[kind], name) in declared, f"{name} {kind} dials an undeclared port"
        assert "readinessProbe" in c and "livenessProbe" in c, name
        annotations = w["spec"]["template"]["metadata"]["annotations"]
        assert annotations["prometheus.io/scrape"] == "true", name
        assert int(annotations["prometheus.io/port"]) in declared, f"{name}: scrape port not declared"


def test_ports_are_the_defaults(rendered: tuple[Obj, ...]) -> None:
    pods, services = workloads(rendered), named(rendered, "Service")
    for name, port in MODEL_SERVERS.items():
        assert ports(container(pods[name]))["grpc"] == port, name
        assert ports(container(pods[name]))["metrics"] == port + defaults.METRICS_OFFSET, name
        assert [p["port"] for p in services[name]["spec"]["ports"]] == [port], name
    orchestrator = ports(container(pods["orchestrator"]))
    assert (orchestrator["http"], orchestrator["link"]) == (defaults.HTTP_PORT, defaults.LINK_PORT)
    outside = [s for s in services.values() if s["spec"].get("type") in ("LoadBalancer", "NodePort")]
    assert [[p["port"] for p in s["spec"]["ports"]] for s in outside] == [[defaults.LINK_PORT]], \
        "exactly one Service reaches outside the cluster, and it carries only the agent link"


def test_pods_use_only_generated_secrets_and_claims(rendered: tuple[Obj, ...]) -> None:
    secrets = {n: set(s["data"]) for n, s in named(rendered, "Secret").items()}
    claims = set(named(rendered, "PersistentVolumeClaim"))
    assert not any("ca.key" in keys for keys in secrets.values()), "the CA's key is in a Secret"
    for name, w in workloads(rendered).items():
        spec, c = w["spec"]["template"]["spec"], container(w)
        templates = {t["metadata"]["name"] for t in w["spec"].get("volumeClaimTemplates", [])}
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for v in volumes.values():
            if "secret" in v:
                assert v["secret"]["secretName"] in secrets, f"{name} mounts Secret {v['secret']} never generated"
            elif "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims, f"{name}: claim {v} not created"
            else:
                pytest.fail(f"{name}: volume {v} is neither a generated Secret nor a claim")
        for mount in c["volumeMounts"]:
            source = volumes.get(mount["name"])
            assert source is not None or mount["name"] in templates, f"{name} mounts unknown volume {mount}"
            if source is not None and "secret" in source and "subPath" in mount:
                assert mount["subPath"] in secrets[source["secret"]["secretName"]], f"{name}: {mount}"
        for e in c.get("env", []):
            assert "valueFrom" not in e, f"{name}: {e['name']} from the environment; mount secrets as files"
        for variable, path in env(c).items():
            if variable in FILE_VARIABLES:
                secret, key = secret_file(path, c, volumes)
                assert key in secrets[secret], f"{name}: {variable}={path}, no key of Secret {secret}"


def secret_file(path: str, c: Obj, volumes: dict[str, Obj]) -> tuple[str, str]:
    """The Secret and key behind a file path in a container (a Secret volume mounted at the path's folder)."""
    folder, key = PurePosixPath(path).parent, PurePosixPath(path).name
    (mount,) = [m for m in c["volumeMounts"] if PurePosixPath(m["mountPath"]) == folder]
    return str(volumes[mount["name"]]["secret"]["secretName"]), key


def test_mutual_tls_on_every_process_and_https_panel(rendered: tuple[Obj, ...]) -> None:
    pods = workloads(rendered)
    for name, w in pods.items():
        variables = env(container(w))
        assert set(variables) <= set(KNOWN_VARIABLES), f"{name} sets variables no code reads: {sorted(variables)}"
        assert variables[tls.ENV["mutual"]] == "1", name
        assert PurePosixPath(variables[tls.ENV["ca"]]).name == tls.CA_FILE, name
        assert PurePosixPath(variables[tls.ENV["cert"]]).name == f"{name}.pem", name
        assert PurePosixPath(variables[tls.ENV["key"]]).name == f"{name}.key", name
    orchestrator = container(pods["orchestrator"])
    variables = env(orchestrator)
    assert (variables[HTTPS_ENV["cert"]], variables[HTTPS_ENV["key"]]) == \
        (variables[tls.ENV["cert"]], variables[tls.ENV["key"]]), "the panel serves HTTPS with its certificate"
    assert all(orchestrator[k]["httpGet"]["scheme"] == "HTTPS" for k in PROBES if k in orchestrator)
    assert pods["orchestrator"]["spec"]["template"]["metadata"]["annotations"]["prometheus.io/scheme"] == "https"


def parse(c: Obj, monkeypatch: pytest.MonkeyPatch) -> Namespace:
    """A container's args as `trisystem.cli.main` parses them, in the container's environment."""
    group, *rest = c["args"]
    assert group in GROUPS, f"{c['name']}: no `trisystem {group}`"
    parser = ArgumentParser(prog=f"trisystem {group}")
    errors = io.StringIO()
    with monkeypatch.context() as m, contextlib.redirect_stderr(errors):
        for variable, value in env(c).items():
            m.setenv(variable, value)
        importlib.import_module(GROUPS[group][0]).register(parser, group)
        try:
            return parser.parse_args(rest)
        except SystemExit:
            pytest.fail(f"trisystem {' '.join(c['args'])}: {errors.getvalue().strip()}")


def test_command_lines_parse_and_name_the_declared_ports(rendered: tuple[Obj, ...],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    pods, services = workloads(rendered), named(rendered, "Service")
    for name, w in pods.items():
        c = container(w)
        args, declared = parse(c, monkeypatch), ports(c)
        assert args.host == "0.0.0.0", f"{name} must listen on the pod's address"
        assert args.tls_ca is not None and args.tls_cert is not None and args.tls_key is not None, name
        if name in MODEL_SERVERS:
            assert (c["args"][0], args.service) == ("serve", name), f"{name} runs {c['args'][:2]}"
            assert args.backend in service_definition(name).registry, f"{name}: unknown backend {args.backend}"
            assert (args.port, args.metrics_port) == (declared["grpc"], declared["metrics"]), name
            parse_options(args.option)
            continue
        assert (args.http_port, args.link_port) == (declared["http"], declared["link"])
        for server in MODEL_SERVERS:
            host, _, port = getattr(args, server).rpartition(":")
            # The Service's name is the DNS name `trisystem certs issue server <name>` puts in the certificate.
            assert host == server and host in services, f"orchestrator dials {server} at {host}"
            assert services[host]["spec"]["selector"].items() <= \
                pods[server]["spec"]["template"]["metadata"]["labels"].items()
            assert int(port) in [p["port"] for p in services[host]["spec"]["ports"]], f"{server} port {port}"


def compose_command(service: str) -> list[str]:
    """A service's command in docker/compose.yaml, each ${VARIABLE:-default} at its default."""
    services = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]
    return [re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", arg) for arg in services[service]["command"]]


def backend_of(args: list[str]) -> tuple[list[str], str, list[str]]:
    """A command line without --backend and --option, the backend, and the options."""
    rest, backend, options, it = [], "", [], iter(args)
    for arg in it:
        if arg == "--backend":
            backend = next(it)
        elif arg == "--option":
            options.append(next(it))
        else:
            rest.append(arg)
    return rest, backend, options


def test_command_lines_are_composes() -> None:
    base, gpu = workloads(render("base")), workloads(render("overlays/gpu"))
    for name in PROCESSES:
        assert container(base[name])["args"] == compose_command(name), name
        assert backend_of(container(gpu[name])["args"])[0] == backend_of(compose_command(name))[0], \
            f"{name}: the GPU overlay changes more than the backend"


def test_gpu_overlay_runs_learned_backends_on_gpus() -> None:
    base, gpu = workloads(render("base")), workloads(render("overlays/gpu"))
    assert not any("nvidia.com/gpu" in container(w)["resources"].get("limits", {}) for w in base.values())
    assert "nvidia.com/gpu" not in container(gpu["orchestrator"])["resources"]["limits"]
    claims = named(render("overlays/gpu"), "PersistentVolumeClaim")
    for name in MODEL_SERVERS:
        spec, c = gpu[name]["spec"]["template"]["spec"], container(gpu[name])
        assert c["resources"]["limits"]["nvidia.com/gpu"] == 1, name
        assert spec["nodeSelector"] and any(t["key"] == "nvidia.com/gpu" for t in spec["tolerations"]), name
        # With no spare GPU a surge pod would never schedule: the rollout must free the GPU first.
        assert gpu[name]["spec"]["strategy"]["rollingUpdate"]["maxSurge"] == 0, name
        _, backend, options = backend_of(c["args"])
        assert backend not in TWIN_ONLY_BACKENDS, f"{name}: {backend} is no learned backend"
        checkpoint = PurePosixPath(parse_options(options)["checkpoint"])
        volumes = {v["name"]: v for v in spec["volumes"]}
        (mount,) = [m for m in c["volumeMounts"] if checkpoint.is_relative_to(m["mountPath"])]
        assert mount.get("readOnly") and volumes[mount["name"]]["persistentVolumeClaim"]["claimName"] in claims


def test_orchestrator_keeps_its_state_on_its_own_claim(rendered: tuple[Obj, ...]) -> None:
    orchestrator = named(rendered, "StatefulSet")["orchestrator"]
    assert orchestrator["spec"]["replicas"] == 1, "one orchestrator: one writer of the task store"
    c = container(orchestrator)
    home = env(c)["TRISYSTEM_HOME"]
    assert f"TRISYSTEM_HOME={home}" in (ROOT / "docker" / "Dockerfile").read_text(), "the image's TRISYSTEM_HOME"
    (claim,) = orchestrator["spec"]["volumeClaimTemplates"]
    assert claim["spec"]["accessModes"] == ["ReadWriteOnce"]
    mounts = {m["mountPath"]: m["name"] for m in c["volumeMounts"]}
    assert mounts[home] == claim["metadata"]["name"], "TRISYSTEM_HOME (runs/, tasks.sqlite3) is on the claim"
    volumes = {v["name"]: v for v in orchestrator["spec"]["template"]["spec"]["volumes"]}
    assert "secret" in volumes[mounts[str(token_path(home))]], "the panel token is mounted where it is read"
