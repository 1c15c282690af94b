"""The shipped Prometheus config, alert rules and Grafana dashboard, checked with Debian's prometheus and promtool
against a real ``atlasvla serve`` under a short load: every dashboard query must return data."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

from tests.tooling import free_port

from .conftest import DEPLOY, ServeProcess, run_episode, wait_for

pytestmark = [pytest.mark.slow(seconds=39), pytest.mark.timeout(600)]

DASHBOARD = DEPLOY / "grafana" / "dashboards" / "atlasvla.json"
RULES = DEPLOY / "prometheus" / "alerts.yml"
RULES_TEST = DEPLOY / "prometheus" / "alerts_test.yml"
SCRAPE_S = 1  # the test's scrape and rule evaluation interval (the shipped config: 5 s / 15 s)
RATE_INTERVAL = "10s"  # what Grafana's $__rate_interval becomes here (at least 4 scrape intervals)
LOAD_S = 15.0
EPISODES = 3


def test_promtool_checks_rules_and_config(prometheus_tools: tuple[str, str]) -> None:
    _, promtool = prometheus_tools
    for args in (["check", "rules", str(RULES)], ["check", "config", str(DEPLOY / "prometheus" / "prometheus.yml")]):
        done = subprocess.run([promtool, *args], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr


def test_promtool_rule_unit_tests(prometheus_tools: tuple[str, str]) -> None:
    _, promtool = prometheus_tools
    done = subprocess.run([promtool, "test", "rules", str(RULES_TEST)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "SUCCESS" in done.stdout, done.stdout + done.stderr


def dashboard_queries() -> tuple[list[tuple[str, str]], list[str]]:
    """(panel title / refId, expr) of every panel target, nested rows included, and the template variables'
    queries."""
    board = json.loads(DASHBOARD.read_text())
    exprs: list[tuple[str, str]] = []

    def walk(panels: list[dict[str, Any]]) -> None:
        for panel in panels:
            walk(panel.get("panels", []))
            for target in panel.get("targets", []):
                if target.get("expr"):
                    exprs.append((f"{panel.get('title')} / {target.get('refId')}", target["expr"]))

    walk(board["panels"])
    variables = []
    for var in board.get("templating", {}).get("list", []):
        if var.get("type") == "query":
            query = var["query"]
            variables.append(query["query"] if isinstance(query, dict) else query)
    return exprs, variables


def substitute(expr: str, job: str) -> str:
    """Grafana's variables as the dashboard's job picker and panel interval would set them."""
    out = expr.replace("$__rate_interval", RATE_INTERVAL).replace("${job}", job).replace("$job", job)
    leftover = re.findall(r"\$\{?\w+", out)
    assert not leftover, f"unknown dashboard variable {leftover} in {expr!r}: teach the test what it becomes"
    return out


class Prometheus:
    def __init__(self, url: str) -> None:
        self.url = url

    def get(self, path: str, **params: str) -> Any:
        query = urllib.parse.urlencode(params)
        with urllib.request.urlopen(f"{self.url}{path}?{query}", timeout=10) as resp:
            body = json.loads(resp.read().decode())
        assert body["status"] == "success", body
        return body["data"]

    def query(self, expr: str, at: float) -> list[dict[str, Any]]:
        data = self.get("/api/v1/query", query=expr, time=f"{at:.3f}")
        assert data["resultType"] == "vector", (expr, data)
        return list(data["result"])


@pytest.fixture
def prometheus(
    prometheus_tools: tuple[str, str], tmp_path: Path, serve_process: Callable[..., ServeProcess]
) -> Iterator[tuple[Prometheus, ServeProcess]]:
    """Debian's prometheus with the shipped prometheus.yml and alerts.yml, its scrape target pointed at a real
    ``atlasvla serve`` (bundled checkpoint) and its intervals shortened for the test."""
    binary, _ = prometheus_tools
    server = serve_process("--max-episodes", "8", "--max-batch", "4")
    conf_dir = tmp_path / "prometheus"
    shutil.copytree(DEPLOY / "prometheus", conf_dir)
    config = (conf_dir / "prometheus.yml").read_text()
    for old, new in (
        ('"atlasvla:9464"', f'"127.0.0.1:{server.metrics_port}"'),
        ("scrape_interval: 5s", f"scrape_interval: {SCRAPE_S}s"),
        ("evaluation_interval: 15s", f"evaluation_interval: {SCRAPE_S}s"),
    ):
        assert config.count(old) == 1, f"the shipped prometheus.yml no longer has {old!r}: update the test"
        config = config.replace(old, new)
    (conf_dir / "prometheus.yml").write_text(config)
    port = free_port()
    log = (tmp_path / "prometheus.log").open("w")
    proc = subprocess.Popen(
        [
            binary,
            f"--config.file={conf_dir / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp_path / 'data'}",
            f"--web.listen-address=127.0.0.1:{port}",
            "--web.enable-lifecycle",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    prom = Prometheus(f"http://127.0.0.1:{port}")

    def ready() -> bool:
        if proc.poll() is not None:
            pytest.fail(f"prometheus exited:\n{(tmp_path / 'prometheus.log').read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"{prom.url}/-/ready", timeout=2) as resp:
                return bool(resp.status == 200)
        except OSError:
            return False

    try:
        wait_for(ready, 60, "prometheus ready")
        yield prom, server
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()


def _load(server: ServeProcess) -> float:
    """EPISODES robots stepping for LOAD_S seconds, plus the failures an operator sees in real life (a step of an
    unknown episode: NOT_FOUND; a retried step: a replay). Returns a time inside the load to query at."""
    from atlasvla_client import PolicyClient, PolicyError
    from atlasvla_client.cli import SMOKE_HAND_TO_CAMERA, SMOKE_INTRINSICS, synthetic_ee_pose

    deadline = time.monotonic() + LOAD_S
    failures: list[BaseException] = []

    def robot(seed: int) -> None:
        try:
            while time.monotonic() < deadline:
                run_episode(server.target, steps=12, seed=seed)
        except BaseException as exc:  # reported by the assertion below
            failures.append(exc)

    threads = [threading.Thread(target=robot, args=(seed,), daemon=True) for seed in range(EPISODES)]
    for t in threads:
        t.start()
    import numpy as np

    rgb = np.zeros((224, 224, 3), dtype=np.uint8)
    with PolicyClient(server.target) as client:
        ep = client.start_episode("wave", SMOKE_INTRINSICS, SMOKE_HAND_TO_CAMERA, seed=9)
        for _ in range(2):  # the same step index twice: the second is answered from the store
            client.step(ep.episode_id, 0, rgb, ee_pose=synthetic_ee_pose(0), gripper=0.0)
        while time.monotonic() < deadline - 1.0:
            with pytest.raises(PolicyError, match="NOT_FOUND"):
                client.step("no-such-episode", 0, rgb, ee_pose=synthetic_ee_pose(0), gripper=0.0)
            time.sleep(1.0)
        client.end_episode(ep.episode_id)
    at = time.time() - 1.0
    for t in threads:
        t.join(60)
    assert not failures, failures
    return at


def test_dashboard_queries_return_data(prometheus: tuple[Prometheus, ServeProcess]) -> None:
    prom, server = prometheus
    wait_for(lambda: bool(prom.query('up{job="atlasvla"} == 1', time.time())), 30, "the first scrape")
    at = _load(server)
    time.sleep(2 * SCRAPE_S + 1)  # the scrapes covering `at` are in

    exprs, variables = dashboard_queries()
    assert len(exprs) >= 20, exprs
    # template variables: label_values(metric, label) is Grafana's; Prometheus answers it as label values
    for query in variables:
        m = re.fullmatch(r"label_values\((\w+),\s*(\w+)\)", query.strip())
        assert m, f"template variable query {query!r} is not label_values(metric, label)"
        values = prom.get(f"/api/v1/label/{m.group(2)}/values", **{"match[]": m.group(1)})
        assert "atlasvla" in values, (query, values)

    empty = []
    for job in ("atlasvla", ".*"):  # one job picked, and "All"
        for where, expr in exprs:
            result = prom.query(substitute(expr, job), at)
            values = [float(r["value"][1]) for r in result]
            if not any(math.isfinite(v) for v in values):
                empty.append(f"{where} (job=~{job!r}): {expr} -> {values}")
    assert not empty, "dashboard queries without data:\n" + "\n".join(empty)


def test_alert_rules_evaluate_and_their_metrics_exist(prometheus: tuple[Prometheus, ServeProcess]) -> None:
    """Every rule evaluates without error on the real metrics, no page fires on a healthy server, and every metric
    a rule or the dashboard reads is exported by the server (a renamed metric would silence an alert)."""
    from atlasvla_client import PolicyClient, PolicyError

    prom, server = prometheus
    run_episode(server.target, steps=4)
    with PolicyClient(server.target) as client, pytest.raises(PolicyError, match="NOT_FOUND"):
        client.end_episode("no-such-episode")  # atlasvla_errors_total{code} exists from the first error on
    wait_for(lambda: bool(prom.query("atlasvla_errors_total > 0", time.time())), 30, "the error scraped")

    def evaluated() -> bool:
        groups = prom.get("/api/v1/rules")["groups"]
        rules = [r for g in groups for r in g["rules"]]
        return bool(rules) and all(r.get("lastEvaluation", "").startswith("20") for r in rules)

    wait_for(evaluated, 30, "a rule evaluation")
    rules = [r for g in prom.get("/api/v1/rules")["groups"] for r in g["rules"]]
    assert {r["name"] for r in rules} >= {
        "AtlasVLATargetDown",
        "AtlasVLANotServing",
        "AtlasVLAStepLatencyP99High",
        "AtlasVLAServerErrors",
        "AtlasVLAEpisodesNearLimit",
        "AtlasVLAReplicasDiffer",
    }
    broken = [(r["name"], r.get("lastError")) for r in rules if r["health"] != "ok"]
    assert not broken, broken
    firing = [a for a in prom.get("/api/v1/alerts")["alerts"] if a["state"] == "firing"]
    assert not firing, firing

    exported = set(prom.get("/api/v1/label/__name__/values", **{"match[]": '{job="atlasvla"}'}))
    referenced = set(re.findall(r"\batlasvla_[a-z_]+", RULES.read_text() + DASHBOARD.read_text()))
    unknown = sorted(name for name in referenced if name not in exported)
    assert not unknown, f"metrics read by alerts.yml / the dashboard that the server does not export: {unknown}"
