"""A live Foxglove WebSocket server (``foxglove-sdk``; the package's ``telemetry`` extra): off
unless asked for, bound to 127.0.0.1 (a robot's telemetry is not for its whole network; reach
it over an SSH tunnel), on its own ``foxglove.Context`` so that nothing else logged in the
process reaches it. ``sim.hil --foxglove-port`` streams the simulated robot's scene and ticks;
the service streams its tick records and its estimate (``[telemetry] foxglove_port``;
``onboard.mcap_export.estimate_update``). Logging never blocks: the
SDK queues for each client and drops for a slow one."""

from __future__ import annotations

from typing import Any

from onboard.mcap_export import (
    TOPIC_ESTIMATE,
    TOPIC_SCENE,
    TOPIC_TICK,
    Truth,
    estimate_update,
    require_telemetry,
    scene_update,
)

HOST = "127.0.0.1"


class LiveServer:
    def __init__(self, port: int, name: str = "superball") -> None:
        require_telemetry("the live Foxglove server (--foxglove-port, [telemetry] foxglove_port)")
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=HOST, port=port, context=self.ctx)
        self.port = int(self.server.port)
        self.ticks = foxglove.Channel(TOPIC_TICK, context=self.ctx)  # any JSON object
        self._scene_channel = SceneUpdateChannel(TOPIC_SCENE, context=self.ctx)
        self._estimate_channel = SceneUpdateChannel(TOPIC_ESTIMATE, context=self.ctx)

    def tick(self, record: dict[str, Any] | str, t_unix_s: float) -> None:
        """A tick record (a dict, or its JSON text as telemetry wrote it)."""
        self.ticks.log(record, log_time=int(t_unix_s * 1e9))

    def estimate(self, record: dict[str, Any], t_unix_s: float) -> None:
        """The service's belief drawn from a tick record (``/superball/estimate``; none before
        it has a bottom face)."""
        belief = estimate_update(record, t_unix_s)
        if belief is not None:
            self._estimate_channel.log(belief, log_time=int(t_unix_s * 1e9))

    def scene(self, t_unix_s: float, node_pos_m: Any, rest_m: Any, bottom: int | None,
              truth: Truth) -> None:  # fmt: skip
        self._scene_channel.log(
            scene_update(t_unix_s, node_pos_m, rest_m, bottom, truth), log_time=int(t_unix_s * 1e9)
        )

    def close(self) -> None:
        self.server.stop()
