"""deploy/: the compose file, the Kubernetes manifests, the Dockerfiles, the systemd unit and
the Zenoh configs, checked against schemas and against each other and the real CLIs.

No Docker engine or cluster runs here, so nothing is built or applied: the checks are the
structure (JSON schemas with closed field lists, so a misspelt key fails), the references
between files (probes to ports, Services and autoscalers to Deployments, Secrets, mounts),
and that every command line parses with the real rise-serve / rise-router parsers.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from helpers import free_port
from jsonschema import Draft202012Validator

from rise_serve.protocol.zenoh_config import zenoh_config
from rise_serve.server import cli, router

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
DOCKERFILES = {"cpu": DEPLOY / "docker" / "Dockerfile.cpu", "cuda": DEPLOY / "docker" / "Dockerfile.cuda"}

# ---------------------------------------------------------------- schemas (the fields that matter, closed)

_STR = {"type": "string", "minLength": 1}
_STRS = {"type": "array", "items": _STR}
_NAME = {"type": "string", "pattern": r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$", "maxLength": 63}
_LABELS = {"type": "object", "additionalProperties": {"type": "string"}}
_POSITIVE = {"type": "integer", "minimum": 1}


def _closed(required: list[str], /, **properties: Any) -> dict[str, Any]:
    """An object with exactly these properties (a misspelt key is an error), `required` among them."""
    return {"type": "object", "required": required, "properties": properties, "additionalProperties": False}


COMPOSE_SERVICE = _closed(
    ["image"],
    image={"type": "string", "pattern": r"^rise-serve:(cpu|cuda)$"},
    build=_closed(["context", "dockerfile"], context=_STR, dockerfile=_STR),
    entrypoint=_STRS,
    command=_STRS,
    environment={"type": "object"},
    env_file={"type": "array", "items": _closed(["path"], path=_STR, required={"type": "boolean"})},
    volumes={"type": "array", "items": {"type": "string", "pattern": r"^[^:]+:/[^:]+(:(ro|rw))?$"}},
    ports={"type": "array", "items": {"type": "string", "pattern": r"^\d+:\d+$"}},
    depends_on={
        "type": "object",
        "additionalProperties": _closed(
            ["condition"],
            condition={"enum": ["service_started", "service_healthy", "service_completed_successfully"]},
        ),
    },
    healthcheck=_closed(
        [],
        test={"type": "array", "prefixItems": [{"enum": ["CMD", "CMD-SHELL"]}], "minItems": 2},
        disable={"type": "boolean"},
        interval=_STR,
        timeout=_STR,
        retries=_POSITIVE,
    ),
    restart={"enum": ["no", "always", "on-failure", "unless-stopped"]},
    stop_signal=_STR,
    stop_grace_period=_STR,
)
COMPOSE = {
    "type": "object",
    "required": ["services"],
    "properties": {
        "name": _STR,
        "services": {"type": "object", "minProperties": 1, "additionalProperties": COMPOSE_SERVICE},
        "volumes": {"type": "object"},
    },
    "patternProperties": {"^x-": {}},
    "additionalProperties": False,
}

_PROBE = _closed(
    [],
    httpGet=_closed(["path", "port"], path=_STR, port={"type": ["string", "integer"]}),
    tcpSocket=_closed(["port"], port={"type": ["string", "integer"]}),
    initialDelaySeconds={"type": "integer", "minimum": 0},
    periodSeconds=_POSITIVE,
    timeoutSeconds=_POSITIVE,
    failureThreshold=_POSITIVE,
)
_QUANTITY = {"type": ["string", "integer"], "pattern": r"^[0-9.]+(m|Ki|Mi|Gi|Ti)?$"}
_RESOURCES = {"type": "object", "additionalProperties": _QUANTITY}
_CONTAINER = _closed(
    ["name", "image", "resources", "securityContext"],
    name=_NAME,
    image={"type": "string", "pattern": r"^rise-serve:(cpu|cuda)$"},
    command=_STRS,
    args=_STRS,
    env={
        "type": "array",
        "items": _closed(
            ["name"],
            name=_STR,
            value={"type": "string"},
            valueFrom=_closed([], secretKeyRef=_closed(["name", "key"], name=_NAME, key=_STR)),
        ),
    },
    ports={"type": "array", "items": _closed(["name", "containerPort"], name=_NAME, containerPort=_POSITIVE)},
    startupProbe=_PROBE,
    readinessProbe=_PROBE,
    livenessProbe=_PROBE,
    resources=_closed(["requests", "limits"], requests=_RESOURCES, limits=_RESOURCES),
    securityContext=_closed(
        ["allowPrivilegeEscalation", "readOnlyRootFilesystem"],
        allowPrivilegeEscalation={"const": False},
        readOnlyRootFilesystem={"const": True},
        capabilities=_closed(["drop"], drop={"const": ["ALL"]}),
    ),
    volumeMounts={
        "type": "array",
        "items": _closed(["name", "mountPath"], name=_NAME, mountPath=_STR, readOnly={"type": "boolean"}),
    },
)
_METADATA = _closed(["name", "labels"], name=_NAME, labels=_LABELS, annotations=_LABELS)
_SELECTOR = _closed(["matchLabels"], matchLabels=_LABELS)
K8S = {
    "Deployment": _closed(
        ["apiVersion", "kind", "metadata", "spec"],
        apiVersion={"const": "apps/v1"},
        kind={"const": "Deployment"},
        metadata=_METADATA,
        spec=_closed(
            ["replicas", "selector", "template"],
            replicas=_POSITIVE,
            selector=_SELECTOR,
            strategy={"type": "object"},
            template=_closed(
                ["metadata", "spec"],
                metadata=_closed(["labels"], labels=_LABELS, annotations=_LABELS),
                spec=_closed(
                    ["containers", "securityContext"],
                    containers={"type": "array", "minItems": 1, "items": _CONTAINER},
                    initContainers={"type": "array", "items": _CONTAINER},
                    securityContext=_closed(
                        ["runAsNonRoot", "runAsUser"],
                        runAsNonRoot={"const": True},
                        runAsUser=_POSITIVE,
                        runAsGroup=_POSITIVE,
                        fsGroup=_POSITIVE,
                    ),
                    terminationGracePeriodSeconds=_POSITIVE,
                    tolerations={"type": "array"},
                    volumes={"type": "array", "items": {"type": "object", "required": ["name"]}},
                ),
            ),
        ),
    ),
    "Service": _closed(
        ["apiVersion", "kind", "metadata", "spec"],
        apiVersion={"const": "v1"},
        kind={"const": "Service"},
        metadata=_METADATA,
        spec=_closed(
            ["selector", "ports"],
            type={"enum": ["ClusterIP", "LoadBalancer", "NodePort"]},
            selector=_LABELS,
            ports={
                "type": "array",
                "items": _closed(["name", "port", "targetPort"], name=_NAME, port=_POSITIVE, targetPort=_STR),
            },
        ),
    ),
    "HorizontalPodAutoscaler": _closed(
        ["apiVersion", "kind", "metadata", "spec"],
        apiVersion={"const": "autoscaling/v2"},
        kind={"const": "HorizontalPodAutoscaler"},
        metadata=_METADATA,
        spec=_closed(
            ["scaleTargetRef", "minReplicas", "maxReplicas", "metrics"],
            scaleTargetRef=_closed(["apiVersion", "kind", "name"], apiVersion=_STR, kind=_STR, name=_NAME),
            minReplicas=_POSITIVE,
            maxReplicas=_POSITIVE,
            metrics={"type": "array", "minItems": 1, "items": {"type": "object", "required": ["type"]}},
            behavior={"type": "object"},
        ),
    ),
    "PodDisruptionBudget": _closed(
        ["apiVersion", "kind", "metadata", "spec"],
        apiVersion={"const": "policy/v1"},
        kind={"const": "PodDisruptionBudget"},
        metadata=_METADATA,
        spec=_closed(["selector"], selector=_SELECTOR, maxUnavailable=_POSITIVE, minAvailable=_POSITIVE),
    ),
    "Secret": _closed(
        ["apiVersion", "kind", "metadata", "type", "stringData"],
        apiVersion={"const": "v1"},
        kind={"const": "Secret"},
        metadata=_METADATA,
        type={"const": "Opaque"},
        stringData={"type": "object", "additionalProperties": {"type": "string"}},
    ),
    "ConfigMap": _closed(
        ["apiVersion", "kind", "metadata", "data"],
        apiVersion={"const": "v1"},
        kind={"const": "ConfigMap"},
        metadata=_METADATA,
        data={"type": "object", "additionalProperties": {"type": "string"}},
    ),
    "PersistentVolumeClaim": _closed(
        ["apiVersion", "kind", "metadata", "spec"],
        apiVersion={"const": "v1"},
        kind={"const": "PersistentVolumeClaim"},
        metadata=_METADATA,
        spec=_closed(
            ["accessModes", "resources"],
            accessModes={"type": "array", "items": {"enum": ["ReadOnlyMany", "ReadWriteMany", "ReadWriteOnce"]}},
            resources=_closed(["requests"], requests=_RESOURCES),
        ),
    ),
    "Kustomization": _closed(
        ["apiVersion", "kind", "resources"],
        apiVersion={"const": "kustomize.config.k8s.io/v1beta1"},
        kind={"const": "Kustomization"},
        resources=_STRS,
    ),
}

# ---------------------------------------------------------------- parsing helpers


def dockerfile(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    logical, current = [], ""
    for line in path.read_text().splitlines():
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        current += line.rstrip()
        if current.endswith("\\"):
            current = current[:-1] + " "
            continue
        logical.append(current)
        current = ""
    return [(text.split(None, 1)[0].upper(), text.split(None, 1)[1].strip()) for text in logical]


def instructions(path: Path, name: str) -> list[str]:
    return [args for instruction, args in dockerfile(path) if instruction == name]


def entrypoint(path: Path) -> list[str]:
    (value,) = instructions(path, "ENTRYPOINT")
    return json.loads(value)


def serve_config(argv: list[str]):
    """What rise-serve would run with: argv as a container passes it, through the real parser."""
    assert argv[0].endswith("rise-serve"), argv
    return cli.config_from_args(cli.build_parser().parse_args(argv[1:]))


def k8s_docs(folder: str) -> list[dict[str, Any]]:
    docs = []
    for path in sorted((DEPLOY / "k8s" / folder).glob("*.yaml")):
        docs += [doc for doc in yaml.safe_load_all(path.read_text()) if doc]
    return docs


def variant_docs(variant: str) -> list[dict[str, Any]]:
    """What `kubectl apply -k deploy/k8s/<variant>` applies, plus the token Secret applied by hand."""
    secret = yaml.safe_load((DEPLOY / "k8s" / "token-secret.example.yaml").read_text())
    return [d for d in k8s_docs("common") + k8s_docs(variant) if d["kind"] != "Kustomization"] + [secret]


def one(docs: list[dict[str, Any]], kind: str, name: str) -> dict[str, Any]:
    (found,) = [d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    return found


def matches(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return selector.items() <= labels.items()


def image_uid(path: Path) -> int:
    (user,) = instructions(path, "USER")
    return int(user)


# ---------------------------------------------------------------- Dockerfiles


def readme_install() -> tuple[str, set[str]]:
    """The constraints file and extras of the README's install command."""
    found = re.search(r'pip install -c (\S+) -e "\.\[([\w,]+)\]"', (REPO / "README.md").read_text())
    assert found, "the README's install command changed; update this test and the Dockerfiles together"
    return found.group(1), set(found.group(2).split(","))


@pytest.mark.parametrize("variant", DOCKERFILES)
def test_dockerfile_installs_the_package_the_readme_installs(variant):
    path = DOCKERFILES[variant]
    constraints, extras = readme_install()
    runs = " ".join(instructions(path, "RUN"))
    installs = re.findall(r'pip install -c (\S+) "\.\[([\w,]+)\]"', runs)
    assert installs, f'{path.name} must install the package with pip install -c {constraints} ".[server]"'
    for file, wanted in installs:
        assert file == constraints and set(wanted.split(",")) == {"server"} and "server" in extras
    # torch is installed first, from a CPU or CUDA index, under the same constraints file
    torch = re.search(r"pip install --index-url \S+ -c (\S+) torch(\s|$)", runs)
    assert torch and torch.group(1) == constraints, f"{path.name}: torch must be installed under {constraints}"
    assert runs.index(torch.group(0)) < runs.index(installs[0][0]), "torch before the package"
    copied = " ".join(instructions(path, "COPY"))
    assert constraints in copied and "pyproject.toml" in copied and "README.md" in copied
    # every folder the package is built from is in the image
    package_dir = re.search(r"^package-dir = \{(.*)\}$", (REPO / "pyproject.toml").read_text(), re.M).group(1)
    folders = {d.split("/")[0] for d in re.findall(r'"rise_serve\.[\w.]+" = "([\w/]+)"', package_dir)}
    assert {"model", "export", "server", "client"} <= folders
    for folder in folders:
        assert f"COPY {folder} " in " ".join(f"COPY {c}" for c in instructions(path, "COPY")), folder


def test_the_torch_pin_is_the_one_of_the_server_extra():
    pins = {line.split("==")[0]: line.split("==")[1] for line in (REPO / "constraints.txt").read_text().split()}
    server_extra = re.search(r"^server = \[(.*?)^\]", (REPO / "pyproject.toml").read_text(), re.M | re.S).group(1)
    assert f'"torch=={pins["torch"]}"' in server_extra


def test_cuda_image_swaps_in_onnxruntime_gpu_and_checks_both_see_cuda():
    runs = " ".join(instructions(DOCKERFILES["cuda"], "RUN"))
    assert "pip uninstall -y onnxruntime" in runs
    assert re.search(r"-c constraints\.txt -c deploy/docker/constraints-cuda\.txt onnxruntime-gpu", runs)
    assert runs.index("pip uninstall -y onnxruntime") > runs.index('".[server]"'), (
        "after the package pulled the CPU one"
    )
    assert "CUDAExecutionProvider" in runs and "torch.version.cuda" in runs
    text = (DEPLOY / "docker" / "constraints-cuda.txt").read_text()
    pins = [line for line in text.splitlines() if line.strip() and not line.startswith("#")]
    assert len(pins) == 1 and pins[0].startswith("onnxruntime-gpu==")
    # the GPU build of the onnxruntime release this checkout's tests ran on
    assert pins[0].split("==")[1] == importlib.metadata.version("onnxruntime")
    assert "--device" in entrypoint(DOCKERFILES["cuda"]) and "cuda" in entrypoint(DOCKERFILES["cuda"])
    assert "torch.version.cuda is None" in " ".join(instructions(DOCKERFILES["cpu"], "RUN"))


@pytest.mark.parametrize("variant", DOCKERFILES)
def test_dockerfile_runs_as_non_root_with_a_readiness_health_check(variant):
    path = DOCKERFILES[variant]
    steps = dockerfile(path)
    users = [args for instruction, args in steps if instruction == "USER"]
    assert users and users[-1] not in ("0", "root"), "the server must not run as root"
    uid = image_uid(path)
    assert any(f"--uid {uid}" in args for instruction, args in steps if instruction == "RUN" and "useradd" in args)
    (health,) = instructions(path, "HEALTHCHECK")
    http = serve_config([*entrypoint(path), *json.loads(instructions(path, "CMD")[0])]).http
    port = http.rpartition(":")[2]
    assert f"127.0.0.1:{port}/readyz" in health and "urlopen" in health
    env = " ".join(instructions(path, "ENV"))
    assert "RISE_SERVE_CACHE=/var/cache/rise-serve" in env
    assert any("chown" in a and "/var/cache/rise-serve" in a for i, a in steps if i == "RUN"), "cache writable"
    assert any("mkdir -p /models" in a for i, a in steps if i == "RUN"), "mount point for read-only models"
    ignore = (path.parent / f"{path.name}.dockerignore").read_text().split()
    assert {".venv", ".git"} <= set(ignore), "the build context must not carry the virtual environment"


# ---------------------------------------------------------------- compose


def test_compose_file_runs_a_router_two_replicas_and_a_load_job():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    Draft202012Validator(COMPOSE).validate(compose)
    services = compose["services"]
    router_service = services["router"]
    replicas = [s for s in services.values() if s.get("entrypoint") is None]
    assert len(replicas) == 2 and set(services) == {"router", "serve-a", "serve-b", "load"}

    # the router runs rise-router with the shipped config, mounted read-only
    assert router_service["entrypoint"] == ["rise-router"]
    args = router.build_parser().parse_args(router_service["command"])
    mount = next(v for v in router_service["volumes"] if str(args.config).startswith(v.split(":")[1]))
    host, container, mode = mount.split(":")
    assert mode == "ro"
    assert (DEPLOY / host / str(args.config).removeprefix(container + "/")).is_file()
    assert "7447" in " ".join(router_service["healthcheck"]["test"]), "the router's health check is its port"

    for replica in replicas:
        assert ((DEPLOY / replica["build"]["context"]).resolve() / replica["build"]["dockerfile"]).is_file()
        config = serve_config([*entrypoint(DOCKERFILES["cpu"]), *replica["command"]])
        assert config.zenoh_mode == "client" and config.zenoh_connect == ("tcp/router:7447",)
        assert str(config.ckpt).startswith("/models/")
        assert any(v.endswith(":/models:ro") for v in replica["volumes"]), "models are mounted read-only"
        assert any(v.split(":")[1] == "/var/cache/rise-serve" for v in replica["volumes"])
        assert replica["depends_on"] == {"router": {"condition": "service_healthy"}}
    caches = [v.split(":")[0] for r in replicas for v in r["volumes"] if v.endswith("/var/cache/rise-serve")]
    assert len(set(caches)) == 2 and set(caches) <= set(compose["volumes"]), "one cache per replica"

    load = services["load"]
    assert load["entrypoint"] == ["rise-load"]
    flags = dict(zip(load["command"][::2], load["command"][1::2], strict=True))
    # through the router, "zenoh" would load one replica (the shared key): robots spread as a fleet's do
    assert flags["--transport"] == "fleet" and flags["--server"] == "tcp/router:7447"
    assert int(flags["--robots"]) > 1 and float(flags["--hz"]) > 0 and float(flags["--duration"]) > 0
    assert {name for name, dep in load["depends_on"].items() if dep["condition"] == "service_healthy"} == {
        "serve-a",
        "serve-b",
    }


def test_compose_load_job_parses_with_rise_load():
    loadtest = pytest.importorskip("rise_serve.client.loadtest.cli", reason="rise-load is not in this checkout yet")
    load = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]["load"]
    args = loadtest.build_parser().parse_args(load["command"])
    assert args.transport == "fleet" and str(args.frames) == "/data/frames"


# ---------------------------------------------------------------- Kubernetes


def test_every_manifest_matches_its_schema():
    for folder in ("common", "cpu", "gpu", "."):
        docs = k8s_docs(folder)
        assert docs, folder
        for doc in docs:
            assert doc["kind"] in K8S, f"{folder}: no schema for {doc['kind']}"
            Draft202012Validator(K8S[doc["kind"]]).validate(doc)


def test_kustomizations_list_every_file_and_both_variants_share_common():
    for folder in ("common", "cpu", "gpu"):
        base = DEPLOY / "k8s" / folder
        (kustomization,) = [d for d in k8s_docs(folder) if d["kind"] == "Kustomization"]
        listed = kustomization["resources"]
        files = {p.name for p in base.glob("*.yaml")} - {"kustomization.yaml"}
        assert files == {r for r in listed if not r.startswith("..")}, folder
        assert all((base / r).exists() for r in listed)
        if folder != "common":
            assert "../common" in listed
    # the placeholder token stays out of every kustomization, so applying one never resets a real token
    assert all(d["kind"] != "Secret" for folder in ("common", "cpu", "gpu") for d in k8s_docs(folder))


@pytest.mark.parametrize("variant", ["cpu", "gpu"])
def test_replicas_wait_for_the_router_before_they_start(variant):
    """The init container waits for the router's port (client mode exits 2 without it); run for real here."""
    docs = variant_docs(variant)
    pod = one(docs, "Deployment", "rise-serve")["spec"]["template"]["spec"]
    (init,), (container,) = pod["initContainers"], pod["containers"]
    assert init["image"] == container["image"] and init["securityContext"] == container["securityContext"]
    *program, host, port = init["command"]
    config = serve_config([*entrypoint(DOCKERFILES["cuda" if variant == "gpu" else "cpu"]), *container["args"]])
    assert config.zenoh_connect == (f"tcp/{host}:{port}",), "it waits for the router the server connects to"
    with socket.socket() as router_port:
        router_port.bind(("127.0.0.1", 0))
        router_port.listen()
        command = [sys.executable if program[0] == "python" else program[0], *program[1:]]
        result = subprocess.run([*command, "127.0.0.1", str(router_port.getsockname()[1])], timeout=30)
    assert result.returncode == 0
    with pytest.raises(subprocess.TimeoutExpired):  # and keeps waiting while nothing listens
        subprocess.run([*command, "127.0.0.1", str(free_port())], timeout=3, capture_output=True)


@pytest.mark.parametrize("variant", ["cpu", "gpu"])
def test_replica_deployment_probes_resources_and_volumes(variant):
    docs = variant_docs(variant)
    deployment = one(docs, "Deployment", "rise-serve")
    pod = deployment["spec"]["template"]
    assert matches(deployment["spec"]["selector"]["matchLabels"], pod["metadata"]["labels"])
    (container,) = pod["spec"]["containers"]
    image = DOCKERFILES["cuda" if variant == "gpu" else "cpu"]
    assert container["image"] == f"rise-serve:{'cuda' if variant == 'gpu' else 'cpu'}"

    # the arguments, through the image's entrypoint and the real parser
    config = serve_config([*entrypoint(image), *container["args"]])
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert int(config.http.rpartition(":")[2]) == ports["http"]
    assert config.runtime.device == ("cuda" if variant == "gpu" else "cpu")
    router_service = one(docs, "Service", "rise-router")
    assert config.zenoh_mode == "client"
    assert config.zenoh_connect == (f"tcp/rise-router:{router_service['spec']['ports'][0]['port']}",)

    # probes: readiness on /readyz, liveness on /healthz, a startup budget for the first export
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    startup = container["startupProbe"]
    assert startup["httpGet"]["port"] == "http" and startup["httpGet"]["path"] in ("/healthz", "/readyz")
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 180, "room for a first-start ONNX export"
    # the drain (engine and HTTP each wait up to 30 s) fits in the grace period
    assert pod["spec"]["terminationGracePeriodSeconds"] >= 35

    # resources; one GPU per pod in the GPU variant and none in the CPU one
    resources = container["resources"]
    assert {"cpu", "memory"} <= set(resources["requests"]) and "memory" in resources["limits"]
    if variant == "gpu":
        assert resources["limits"]["nvidia.com/gpu"] == 1 == resources["requests"].get("nvidia.com/gpu", 1)
    else:
        assert "nvidia.com/gpu" not in resources["limits"] and "nvidia.com/gpu" not in resources["requests"]

    # non-root as the image's user; models read-only; writable cache and /tmp on a read-only root
    assert pod["spec"]["securityContext"]["runAsUser"] == image_uid(image)
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
    models = mounts["/models"]
    assert models["readOnly"] is True and volumes[models["name"]]["persistentVolumeClaim"]["readOnly"] is True
    one(docs, "PersistentVolumeClaim", volumes[models["name"]]["persistentVolumeClaim"]["claimName"])
    assert str(config.ckpt).startswith("/models/")
    env = {e["name"]: e for e in container["env"]}
    assert env["RISE_SERVE_CACHE"]["value"] in mounts and not mounts[env["RISE_SERVE_CACHE"]["value"]].get("readOnly")
    assert "/tmp" in mounts

    # the token comes from a Secret that exists and has that key
    ref = env["RISE_SERVE_TOKEN"]["valueFrom"]["secretKeyRef"]
    assert ref["key"] in one(docs, "Secret", ref["name"])["stringData"]


@pytest.mark.parametrize("variant", ["cpu", "gpu"])
def test_service_autoscaler_and_budget_point_at_the_replicas(variant):
    docs = variant_docs(variant)
    deployment = one(docs, "Deployment", "rise-serve")
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    port_names = {p["name"] for p in deployment["spec"]["template"]["spec"]["containers"][0]["ports"]}
    service = one(docs, "Service", "rise-serve")
    assert matches(service["spec"]["selector"], pod_labels)
    assert {p["targetPort"] for p in service["spec"]["ports"]} <= port_names

    hpa = one(docs, "HorizontalPodAutoscaler", "rise-serve")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "rise-serve"}
    assert 2 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"], "two replicas, so a failover has a target"
    if variant == "gpu":  # CPU use says little about a GPU server: scale on its queue
        assert hpa["spec"]["metrics"][0]["pods"]["metric"]["name"] == "rise_queue_depth"
    else:
        assert hpa["spec"]["metrics"][0]["resource"]["name"] == "cpu"
    pdb = one(docs, "PodDisruptionBudget", "rise-serve")
    assert matches(pdb["spec"]["selector"]["matchLabels"], pod_labels)


def test_router_manifest_runs_rise_router_with_the_configmap():
    docs = variant_docs("cpu")
    deployment = one(docs, "Deployment", "rise-router")
    pod = deployment["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    assert container["command"] == ["rise-router"]
    args = router.build_parser().parse_args(container["args"])
    mount = next(m for m in container["volumeMounts"] if str(args.config).startswith(m["mountPath"]))
    assert mount["readOnly"] is True
    volume = next(v for v in pod["spec"]["volumes"] if v["name"] == mount["name"])
    data = one(docs, "ConfigMap", volume["configMap"]["name"])["data"]
    text = data[args.config.name]
    config = zenoh.Config.from_json5(text)
    assert json.loads(config.get_json("mode")) == "router"
    shipped = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    for key in ("listen/endpoints", "scouting/multicast/enabled", "transport/unicast/max_sessions"):
        assert config.get_json(key) == shipped.get_json(key), f"the ConfigMap differs from router.json5 at {key}"
    port = int(json.loads(config.get_json("listen/endpoints"))[0].rpartition(":")[2])
    service = one(docs, "Service", "rise-router")
    assert matches(service["spec"]["selector"], pod["metadata"]["labels"])
    assert {p["containerPort"] for p in container["ports"]} == {port}
    assert container["readinessProbe"]["tcpSocket"]["port"] in {p["name"] for p in container["ports"]}


# ---------------------------------------------------------------- systemd


def unit_entries(path: Path) -> dict[str, list[str]]:
    entries: dict[str, list[str]] = {}
    text = re.sub(r"\\\n\s*", " ", path.read_text())
    for line in text.splitlines():
        if "=" in line and not line.lstrip().startswith(("#", "[")):
            key, _, value = line.partition("=")
            entries.setdefault(key.strip(), []).append(value.strip())
    return entries


def test_systemd_unit_runs_rise_serve_hardened_with_the_token_from_a_file(tmp_path):
    path = DEPLOY / "systemd" / "rise-serve.service"
    unit = unit_entries(path)
    (exec_start,) = unit["ExecStart"]
    config = serve_config(shlex.split(exec_start))
    assert config.zenoh_mode == "peer" and config.ckpt is not None
    assert unit["User"][0] not in ("root", "0") and unit["EnvironmentFile"][0].lstrip("-").startswith("/etc/")
    assert int(unit["TimeoutStopSec"][0]) >= 35 and unit["KillSignal"] == ["SIGTERM"]
    for option in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "RestrictSUIDSGID", "LockPersonality"):
        assert unit[option] == ["yes"], option
    assert unit["ProtectSystem"] == ["strict"] and unit["CapabilityBoundingSet"] == [""]
    assert str(config.ckpt).startswith(unit["ReadOnlyPaths"][0])
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed; the unit's syntax was not verified")
    # verify insists that ExecStart's binary exists: point it at this checkout's rise-serve
    local = tmp_path / "rise-serve.service"
    local.write_text(
        path.read_text().replace("/opt/rise-serve/bin/rise-serve", shutil.which("rise-serve") or "/bin/true")
    )
    result = subprocess.run([analyze, "verify", str(local)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


# ---------------------------------------------------------------- Zenoh configs


ZENOH_CONFIGS = sorted((DEPLOY / "zenoh").glob("*.json5"))


@pytest.mark.parametrize("path", ZENOH_CONFIGS, ids=lambda p: p.name)
def test_zenoh_config_loads_in_zenoh(path):
    config = zenoh.Config.from_file(str(path))  # zenoh rejects unknown keys and wrong types
    mode = path.name.split("-")[0].split(".")[0]
    assert json.loads(config.get_json("mode")) == mode
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("name", ["peer", "client", "client-tls"])
def test_rise_serve_with_only_a_zenoh_config_keeps_its_mode_and_endpoints(name):
    """`rise-serve --zenoh-config FILE`, as the files' own comments say to run it: the file decides."""
    path = DEPLOY / "zenoh" / f"{name}.json5"
    config = serve_config(["rise-serve", "--ckpt", "/models/model.rise", "--zenoh-config", str(path)])
    written = zenoh.Config.from_file(str(path))
    made = zenoh_config(config.zenoh_mode, config.zenoh_listen, config.zenoh_connect, config_file=str(path))
    for key in ("mode", "listen/endpoints", "connect/endpoints"):
        assert json.loads(made.get_json(key)) == json.loads(written.get_json(key)), key
    # a flag still wins over the file
    moved = serve_config(
        ["rise-serve", "--ckpt", "/m.rise", "--zenoh-config", str(path), "--zenoh-listen", "tcp/0.0.0.0:1"]
    )
    assert moved.zenoh_mode == "peer" and moved.zenoh_listen == ("tcp/0.0.0.0:1",)


def ask_until_answered(session: zenoh.Session, key: str, timeout: float = 10) -> list[bytes]:
    """Ask until an answer comes: a queryable declared a moment ago may not have reached the router."""
    deadline = time.monotonic() + timeout
    while True:
        replies = [r.ok.payload.to_bytes() for r in session.get(key, timeout=3) if r.ok is not None]
        if replies or time.monotonic() > deadline:
            return replies
        time.sleep(0.05)


def test_router_client_and_peer_configs_carry_a_query():
    """The plain configs as shipped (only the endpoints moved to free loopback ports) work together."""
    router_ep, peer_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    files = {name: str(DEPLOY / "zenoh" / f"{name}.json5") for name in ("router", "client", "peer")}
    sessions = [zenoh.open(zenoh_config("router", listen=[router_ep], config_file=files["router"]))]
    try:
        server = zenoh.open(zenoh_config("client", connect=[router_ep], config_file=files["client"]))
        robot = zenoh.open(zenoh_config("client", connect=[router_ep], config_file=files["client"]))
        peer = zenoh.open(zenoh_config("peer", listen=[peer_ep], config_file=files["peer"]))
        direct = zenoh.open(zenoh_config("client", connect=[peer_ep], config_file=files["client"]))
        sessions += [server, robot, peer, direct]
        server.declare_queryable("rise/cfg/infer", lambda q: (q.reply("rise/cfg/infer", b"via-router"), q.drop()))
        peer.declare_queryable("rise/cfg/infer", lambda q: (q.reply("rise/cfg/infer", b"direct"), q.drop()))
        assert ask_until_answered(robot, "rise/cfg/infer") == [b"via-router"]
        assert ask_until_answered(direct, "rise/cfg/infer") == [b"direct"]
    finally:
        for session in reversed(sessions):
            session.close()
