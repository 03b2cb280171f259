"""PX4's multi-vehicle port layout: one shared GCS link for all, one API link per pursuer."""

from __future__ import annotations

from sitl_helpers import Gcs, free_udp_port

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario


async def test_each_pursuer_has_its_own_link_that_serves_only_it() -> None:
    base = free_udp_port()
    shared = Gcs()
    api = Gcs(base)  # pursuer 1 (instance 0) sends its API link to base + 0
    try:
        async with MockSitl(
            load_scenario("3v1-fan"),
            speedup=5.0,
            gcs=("127.0.0.1", shared.port),
            api_base_port=base,
        ) as sitl:
            assert sitl.api_target_ports == {1: base, 2: base + 1, 3: base + 2}
            assert set(sitl.api_local_ports) == {1, 2, 3}
            assert len({sitl.gcs_local_port, *sitl.api_local_ports.values()}) == 4
            on_api = {m.get_srcSystem() for m in await api.collect(0.5)}
            assert on_api == {1}
            on_shared = {m.get_srcSystem() for m in await shared.collect(0.5)}
            assert on_shared == {1, 2, 3, 101}
            # Pursuer 1's link does not reach pursuer 2, even when asked by system id.
            api.mav.command_long_send(2, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
            assert await api.command(1, 31010) == mavlink.MAV_RESULT_UNSUPPORTED
            assert sitl.counters()["not_for_us"] == 1
            assert sitl.vehicle(2).counters.commands == 0
            # The same vehicle answers on both of its links.
            assert await shared.command(1, 31010) == mavlink.MAV_RESULT_UNSUPPORTED
            assert sitl.vehicle(1).counters.commands == 2
            link = sitl.link_counters()
            assert link["api1"].messages_rx >= 2 and link["gcs"].messages_rx >= 1
    finally:
        api.close()
        shared.close()
