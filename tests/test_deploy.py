"""deploy/: the Grafana dashboard, Prometheus and compose files, checked without docker.

No container engine runs here, so what can be checked is: every file parses; every path
the compose file mounts or builds from exists; the ports and names the files refer to
agree with each other (Prometheus scrapes where swarmctl serves, Grafana's datasource is
the Prometheus service, the dashboard's datasource uid is the provisioned one); and every
metric and label the dashboard queries is in the ``/metrics`` of a real running
``swarmctl serve`` (real uvicorn, real mosquitto, a forward target, an engagement flying
against the mock).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from mosquitto import free_tcp_port, running_broker
from prometheus_client.parser import text_string_to_metric_families

from swarmcore import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "swarmctl.json"
#: ``swarmctl`` with its lockstep clock paced at real time: the scrapes come in real time,
#: and a loaded host must not starve the engagement (tests/paced_swarmctl.py)
PACED = [sys.executable, str(Path(__file__).with_name("paced_swarmctl.py")), "1"]
# Names in PromQL that are functions or keywords, not metrics or labels.
_PROMQL_WORDS = {"sum", "max", "min", "avg", "rate", "increase", "by", "without"}


def _yaml(path: Path) -> Any:
    return yaml.safe_load(path.read_text())


def _dashboard() -> dict[str, Any]:
    return json.loads(DASHBOARD.read_text())


def _queries() -> list[tuple[str, str]]:
    """(expr, legendFormat) of every target of every panel."""
    out = []
    for panel in _dashboard()["panels"]:
        for t in panel.get("targets", []):
            out.append((t["expr"], t.get("legendFormat", "")))
    return out


def _metric_names(expr: str) -> set[str]:
    return set(re.findall(r"\b(swarmctl_[a-z0-9_]+)\b", expr))


def _labels_used(expr: str, legend: str) -> set[str]:
    """Labels a query groups by or selects on, and those its legend prints."""
    used: set[str] = set()
    for group in re.findall(r"\bby \(([^)]*)\)", expr):
        used |= {g.strip() for g in group.split(",") if g.strip()}
    used |= set(re.findall(r"([a-z_]+)\s*=~?\s*\"", expr))
    used |= set(re.findall(r"\{\{\s*([a-z_]+)\s*\}\}", legend))
    return used - {"instance", "job"}  # Prometheus adds those at scrape time


# ---------------------------------------------------------------------- the files
def test_dashboard_json_is_a_provisionable_dashboard() -> None:
    dash = _dashboard()
    assert dash["uid"] == "swarmctl" and dash["title"]
    ds = _yaml(DEPLOY / "grafana/provisioning/datasources/prometheus.yaml")
    (source,) = ds["datasources"]
    assert source["type"] == "prometheus"
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)), "panel ids repeat"
    for p in dash["panels"]:
        pos = p["gridPos"]
        assert {"x", "y", "w", "h"} <= set(pos) and pos["x"] + pos["w"] <= 24, p["title"]
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] == source["uid"], p["title"]
        assert p["targets"], f"panel {p['title']!r} queries nothing"
        for t in p["targets"]:
            assert t["datasource"]["uid"] == source["uid"]
            assert _metric_names(t["expr"]), t["expr"]
            assert t["expr"].count("(") == t["expr"].count(")"), t["expr"]
    (var,) = dash["templating"]["list"]
    assert var["datasource"]["uid"] == source["uid"]
    # What the issue asks to see: tick latency, misses, link counters, swaps.
    names = set().union(*(_metric_names(e) for e, _ in _queries()))
    for wanted in (
        "swarmctl_tick_latency_ms",
        "swarmctl_deadline_misses_total",
        "swarmctl_link_frames_total",
        "swarmctl_link_errors_total",
        "swarmctl_policy_swaps_total",
        "swarmctl_forward_frames_total",
    ):
        assert wanted in names


def test_compose_services_ports_and_mounts_point_at_what_exists() -> None:
    compose = _yaml(DEPLOY / "compose.yaml")
    services = compose["services"]
    assert set(services) == {"swarmctl", "mosquitto", "prometheus", "grafana"}
    for name, svc in services.items():
        for vol in svc.get("volumes", []):
            source, target = vol.split(":")[:2]
            if source.startswith("."):
                assert (DEPLOY / source).exists(), f"{name} mounts {source}, which is missing"
            else:
                assert source in compose["volumes"], f"{name}: named volume {source} undeclared"
            assert target.startswith("/")
        for dep in svc.get("depends_on", []):
            assert dep in services
    build = services["swarmctl"]["build"]
    context = (DEPLOY / build["context"]).resolve()
    dockerfile = context / build["dockerfile"]
    assert context == ROOT and dockerfile.is_file()
    # Every COPY source of the image exists (a package moved out would break the build).
    for line in dockerfile.read_text().splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (context / src).exists(), f"Dockerfile copies {src}, which is missing"
    ports = {s: [p.split(":")[0] for p in svc.get("ports", [])] for s, svc in services.items()}
    assert ports["mosquitto"] == ["1883"] and ports["prometheus"] == ["9090"]
    assert ports["grafana"] == ["3000"]
    # Prometheus scrapes the port the image serves its API on, through the host gateway.
    api_port = re.search(r'"--api", "0\.0\.0\.0:(\d+)"', dockerfile.read_text())
    assert api_port is not None
    prom = _yaml(DEPLOY / "prometheus.yml")
    (job,) = prom["scrape_configs"]
    assert job["metrics_path"] == "/metrics"
    (targets,) = [sc["targets"] for sc in job["static_configs"]]
    assert targets == [f"host.docker.internal:{api_port.group(1)}"]
    assert "host.docker.internal:host-gateway" in services["prometheus"]["extra_hosts"]
    prom_mounts = services["prometheus"]["volumes"]
    assert any(v.endswith(":/etc/prometheus/prometheus.yml:ro") for v in prom_mounts)
    # Grafana: its datasource is the prometheus service; its dashboards folder is mounted
    # where the provider reads, and the home dashboard is the one shipped.
    ds = _yaml(DEPLOY / "grafana/provisioning/datasources/prometheus.yaml")["datasources"][0]
    assert ds["url"] == "http://prometheus:9090"
    (provider,) = _yaml(DEPLOY / "grafana/provisioning/dashboards/swarmctl.yaml")["providers"]
    mounts = dict(v.split(":")[:2] for v in services["grafana"]["volumes"])
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    home = services["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{provider['options']['path']}/{DASHBOARD.name}"


# ---------------------------------------------------------------------- a real /metrics
def _scrape(url: str) -> dict[str, list[Any]]:
    """Sample name -> samples, from a real /metrics."""
    text = httpx.get(url + "/metrics", timeout=10).text
    out: dict[str, list[Any]] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out.setdefault(s.name, []).append(s)
    return out


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_every_metric_the_dashboard_queries_is_served(tmp_path: Path) -> None:
    base = load_scenario("3v1-fan")  # a wide arena: the engagement flies on while we scrape
    sc = base.model_copy(update={"arena": base.arena.model_copy(update={"radius_m": 6000.0})})
    scenario = tmp_path / "wide.toml"
    scenario.write_text(sc.to_toml())
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}"
    other_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a forward target
    other_gcs.bind(("127.0.0.1", 0))
    with running_broker() as broker, other_gcs:
        cfg = tmp_path / "swarmctl.toml"
        cfg.write_text(
            f'[api]\nport = {port}\n[mqtt]\nurl = "{broker.url}"\n'
            f'[vehicles]\nforward = ["udp:127.0.0.1:{other_gcs.getsockname()[1]}"]\n'
            f'[engagement]\nscenario = "{scenario}"\nspeedup = "max"\nautostart = true\n'
        )
        env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMCTL_")}
        proc = subprocess.Popen(
            [*PACED, "serve", "--config", str(cfg)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env | {"SWARMCTL_TOKEN": "T"},
        )
        try:
            deadline = time.monotonic() + 120
            samples: dict[str, list[Any]] = {}
            while time.monotonic() < deadline:  # flying, MQTT up, packets counted
                try:
                    samples = _scrape(url)
                except httpx.HTTPError:
                    time.sleep(0.2)
                    continue
                ticks = samples.get("swarmctl_ticks_total", [])
                mqtt = samples.get("swarmctl_mqtt_connected", [])
                if ticks and ticks[0].value > 0 and mqtt and mqtt[0].value == 1:
                    break
                time.sleep(0.2)
            # A refused upload, so the rejections counter has a sample too.
            r = httpx.put(
                url + "/policy",
                content=b"not a checkpoint",
                headers={"authorization": "Bearer T", "content-type": "application/octet-stream"},
                timeout=30,
            )
            assert r.status_code == 400, r.text
            samples = _scrape(url)
        finally:
            proc.terminate()
            _out, err = proc.communicate(timeout=60)
    assert samples.get("swarmctl_ticks_total"), f"never flew: {err[-2000:]}"
    missing: list[str] = []
    for expr, legend in _queries():
        labels = _labels_used(expr, legend)
        for name in _metric_names(expr):
            got = samples.get(name)
            if not got:
                missing.append(f"{name} (in {expr})")
                continue
            have = set().union(*(s.labels for s in got))
            if not labels <= have:
                missing.append(f"{name}: labels {sorted(labels - have)} (in {expr})")
    assert not missing, "the dashboard queries what /metrics does not serve:\n" + "\n".join(missing)
    relayed = {s.labels["direction"]: s.value for s in samples["swarmctl_forward_frames_total"]}
    assert relayed["to_gcs"] > 0  # the counters move, not only exist
