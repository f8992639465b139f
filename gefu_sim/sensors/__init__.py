"""Sensor models: the DVS emulator, the APS frame model, event frames and model inputs."""

from gefu_sim.sensors.aps import APSConfig, APSSensor
from gefu_sim.sensors.dvs import DVSEmulator, log_response
from gefu_sim.sensors.dvs_config import DVSConfig
from gefu_sim.sensors.event_frames import event_frames, event_histogram
from gefu_sim.sensors.events import EVENT_DTYPE, make_events
from gefu_sim.sensors.inputs import STRATEGIES, EventScaling, EventStatsAccumulator, InputSpec, build_input

__all__ = [
    "APSConfig",
    "APSSensor",
    "DVSConfig",
    "DVSEmulator",
    "EVENT_DTYPE",
    "STRATEGIES",
    "EventScaling",
    "EventStatsAccumulator",
    "InputSpec",
    "build_input",
    "event_frames",
    "event_histogram",
    "log_response",
    "make_events",
]
