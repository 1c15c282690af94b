"""The shipped Kubernetes manifests and the routing proxy's config: schema-valid (kubernetes-validate, strict) and
consistent with each other and with the server's settings."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from atlasvla.server.settings import ServerSettings
from tests.tooling import missing

from .conftest import DEPLOY, NGINX_CONF

K8S = DEPLOY / "k8s"
FLEET = K8S / "atlasvla-fleet.yaml"
REPLICAS_CONF = DEPLOY / "nginx" / "atlasvla-replicas.conf"
NAMESPACE = "default"


def documents(path: Path) -> list[dict[str, Any]]:
    return [d for d in yaml.safe_load_all(path.read_text(encoding="utf-8")) if d]


def one(docs: list[dict[str, Any]], kind: str, name: str) -> dict[str, Any]:
    found = [d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind} {name}, found {len(found)}"
    return found[0]


@pytest.mark.parametrize("path", sorted(K8S.glob("*.yaml")), ids=lambda p: p.name)
def test_manifests_are_valid_kubernetes(path):
    try:
        import kubernetes_validate
    except ImportError:
        missing("kubernetes-validate is not installed (pip install -e '.[dev]')")
    version = kubernetes_validate.latest_version()
    docs = documents(path)
    assert docs
    for doc in docs:
        kubernetes_validate.validate(doc, version, strict=True)


def test_router_config_is_the_shipped_nginx_config():
    cm = one(documents(FLEET), "ConfigMap", "atlasvla-router-nginx")
    assert cm["data"]["atlasvla.conf"] == NGINX_CONF.read_text(encoding="utf-8")
    assert cm["data"]["atlasvla-replicas.conf"] == REPLICAS_CONF.read_text(encoding="utf-8")
    conf = NGINX_CONF.read_text(encoding="utf-8")
    assert "hash $http_x_robot_id consistent;" in conf
    assert "include atlasvla-replicas.conf;" in conf
    assert "grpc_pass grpc://atlasvla_replicas;" in conf


def test_router_upstream_lists_the_statefulset_pods():
    docs = documents(FLEET)
    sts = one(docs, "StatefulSet", "atlasvla-replica")
    headless = one(docs, "Service", sts["spec"]["serviceName"])
    assert headless["spec"]["clusterIP"] == "None"
    assert headless["spec"]["publishNotReadyAddresses"] is True  # a draining replica keeps its robots
    labels = sts["spec"]["template"]["metadata"]["labels"]
    assert headless["spec"]["selector"].items() <= labels.items()
    assert sts["spec"]["selector"]["matchLabels"].items() <= labels.items()
    port = next(p["port"] for p in headless["spec"]["ports"] if p["name"] == "grpc")
    servers = re.findall(r"^server (\S+) ", REPLICAS_CONF.read_text(encoding="utf-8"), flags=re.M)
    name, service = sts["metadata"]["name"], headless["metadata"]["name"]
    expected = [f"{name}-{i}.{service}.{NAMESPACE}.svc.cluster.local:{port}" for i in range(sts["spec"]["replicas"])]
    assert servers == expected

    container = sts["spec"]["template"]["spec"]["containers"][0]
    env = {e["name"]: e for e in container["env"]}
    assert env["ATLASVLA_REPLICA_NAME"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"


def test_router_deployment_and_service():
    docs = documents(FLEET)
    router = one(docs, "Deployment", "atlasvla-router")
    pod = router["spec"]["template"]["spec"]
    container = pod["containers"][0]
    mount = next(m for m in container["volumeMounts"] if m["name"] == "config")
    config_volume = next(v for v in pod["volumes"] if v["name"] == "config")
    assert config_volume["configMap"]["name"] == "atlasvla-router-nginx"
    assert f"{mount['mountPath']}/atlasvla.conf" in container["command"]
    listen = re.search(r"listen (\d+) http2;", NGINX_CONF.read_text(encoding="utf-8"))
    assert listen is not None
    grpc_port = next(p for p in container["ports"] if p["name"] == "grpc")
    assert grpc_port["containerPort"] == int(listen.group(1))
    service = one(docs, "Service", "atlasvla-router")
    assert service["spec"]["selector"].items() <= router["spec"]["template"]["metadata"]["labels"].items()
    assert [p["targetPort"] for p in service["spec"]["ports"]] == ["grpc"]


def test_disruption_budgets_select_their_pods():
    docs = documents(FLEET)
    for workload, kind in (("atlasvla-replica", "StatefulSet"), ("atlasvla-router", "Deployment")):
        pdb = one(docs, "PodDisruptionBudget", workload)
        labels = one(docs, kind, workload)["spec"]["template"]["metadata"]["labels"]
        assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert one(docs, "PodDisruptionBudget", "atlasvla-replica")["spec"]["maxUnavailable"] == 1


@pytest.mark.parametrize(
    "path, config, kind, name",
    [
        (K8S / "atlasvla.yaml", "atlasvla-config", "Deployment", "atlasvla"),
        (FLEET, "atlasvla-fleet-config", "StatefulSet", "atlasvla-replica"),
    ],
    ids=["single", "fleet"],
)
def test_servers_drain_within_the_termination_grace(path, config, kind, name):
    docs = documents(path)
    settings = one(docs, "ConfigMap", config)["data"]
    known = {f"ATLASVLA_{f.upper()}" for f in ServerSettings.model_fields}
    assert set(settings) <= known, f"unknown settings: {sorted(set(settings) - known)}"
    pod = one(docs, kind, name)["spec"]["template"]["spec"]
    drain = float(settings["ATLASVLA_DRAIN_DELAY_S"]) + float(settings["ATLASVLA_DRAIN_GRACE_S"])
    assert pod["terminationGracePeriodSeconds"] >= drain + 10  # margin: writing state, process exit
    container = pod["containers"][0]
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["grpc"]["port"] == int(settings["ATLASVLA_PORT"])
