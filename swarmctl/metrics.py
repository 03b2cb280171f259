"""Prometheus metrics of the control plane, read live at scrape time.

One :class:`~prometheus_client.CollectorRegistry` per app (no process-global registry),
filled by a collector that reads the controller's, the hot-swap manager's and the MQTT
publisher's counters when ``/metrics`` is scraped: the control tick never touches a
metric object. The links' and forward targets' counters are the flying engagement's
(labelled by link URL / forward target; they restart with each engagement, which
Prometheus' ``rate()`` takes as a counter reset).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from swarmctl.api.host import PlaneState
    from swarmctl.bridge import Bridge

__all__ = ["PlaneCollector", "make_registry"]


class PlaneCollector(Collector):
    def __init__(self, plane: PlaneState) -> None:
        self.plane = plane

    def collect(self) -> Iterator[Metric]:
        plane = self.plane
        host = plane.host
        running = GaugeMetricFamily(
            "swarmctl_engagement_running", "1 while an engagement is starting or flying"
        )
        running.add_metric([], 1.0 if host.flying else 0.0)
        yield running

        ctl = host.last_controller
        if ctl is not None:
            s = ctl.stats
            for name, value, doc in (
                ("swarmctl_ticks", s.ticks, "control ticks of the current/last engagement"),
                ("swarmctl_deadline_misses", s.deadline_misses, "control deadlines missed"),
                ("swarmctl_policy_errors", s.policy_errors, "ticks flown by the fallback"),
                ("swarmctl_setpoints_sent", s.setpoints_sent, "SET_ATTITUDE_TARGET messages"),
            ):
                c = CounterMetricFamily(name, doc)
                c.add_metric([], float(value))
                yield c
            summary = s.summary()
            lat = GaugeMetricFamily(
                "swarmctl_tick_latency_ms", "tick compute latency", labels=["quantile"]
            )
            for q, key in (("0.5", "latency_ms_p50"), ("0.99", "latency_ms_p99")):
                if summary.get(key) is not None:
                    lat.add_metric([q], float(summary[key]))
            yield lat
            jit = GaugeMetricFamily(
                "swarmctl_tick_jitter_ms", "tick wake-up lateness", labels=["quantile"]
            )
            if summary.get("jitter_ms_p99") is not None:
                jit.add_metric(["0.99"], float(summary["jitter_ms_p99"]))
            yield jit

        if host.bridge is not None:
            yield from _link_metrics(host.bridge)

        pm = plane.policies
        swaps = CounterMetricFamily(
            "swarmctl_policy_swaps", "policy swaps and rollbacks", labels=["action"]
        )
        for action in ("swap", "rollback"):
            swaps.add_metric([action], float(sum(e.action == action for e in pm.history)))
        yield swaps
        rej = CounterMetricFamily(
            "swarmctl_policy_upload_rejections", "refused uploads by reason", labels=["reason"]
        )
        for code, n in sorted(pm.rejections.items()):
            rej.add_metric([code], float(n))
        yield rej

        pub = plane.publisher
        if pub is not None:
            st = pub.stats
            conn = GaugeMetricFamily("swarmctl_mqtt_connected", "1 while the broker is connected")
            conn.add_metric([], 1.0 if st.connected else 0.0)
            yield conn
            sent = CounterMetricFamily("swarmctl_mqtt_sent", "messages sent", labels=["kind"])
            for kind, n in st.sent.items():
                sent.add_metric([kind], float(n))
            yield sent
            dropped = CounterMetricFamily(
                "swarmctl_mqtt_dropped", "messages dropped (queue full)", labels=["kind"]
            )
            for kind, n in st.dropped.items():
                dropped.add_metric([kind], float(n))
            yield dropped


# LinkStats fields by family: (metric, help, label, the LinkStats fields)
_LINK_FAMILIES: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    ("swarmctl_link_frames", "MAVLink frames", "direction", ("received", "sent")),
    (
        "swarmctl_link_errors",
        "frames refused or lost on a link",
        "kind",
        ("bad_crc", "garbage", "unknown_ids", "dropped", "handler_errors", "send_errors"),
    ),
    (
        "swarmctl_link_signing_rejected",
        "frames refused by MAVLink 2 signing",
        "kind",
        ("unsigned", "mavlink1", "bad_signature", "replayed"),
    ),
    (
        "swarmctl_link_connection_events",
        "tcp links: drops, failed attempts, reconnections",
        "kind",
        ("disconnects", "connect_failures", "reconnects"),
    ),
)
_FORWARD_FAMILIES: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    (
        "swarmctl_forward_frames",
        "frames relayed to and from another ground station",
        "direction",
        ("to_gcs", "from_gcs", "to_vehicles"),
    ),
    (
        "swarmctl_forward_dropped",
        "frames not relayed",
        "reason",
        ("filtered", "unroutable", "garbage", "send_errors"),
    ),
)


def _families(
    specs: tuple[tuple[str, str, str, tuple[str, ...]], ...],
    key: str,
    rows: dict[str, dict[str, Any]],
) -> Iterator[Metric]:
    for name, doc, label, keys in specs:
        fam = CounterMetricFamily(name, doc, labels=[key, label])
        for url, counters in rows.items():
            for k in keys:
                fam.add_metric([url, k], float(counters[k]))
        yield fam


def _link_metrics(bridge: Bridge) -> Iterator[Metric]:
    yield from _families(_LINK_FAMILIES, "link", bridge.link_stats())
    forward = bridge.forward_stats()
    if forward:
        yield from _families(_FORWARD_FAMILIES, "target", forward)
        modes = CounterMetricFamily(
            "swarmctl_forward_mode_requests", "mode changes it asked for", labels=["target"]
        )
        for url, counters in forward.items():
            modes.add_metric([url], float(counters["mode_requests"]))
        yield modes


def make_registry(plane: PlaneState) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(PlaneCollector(plane))
    return registry
