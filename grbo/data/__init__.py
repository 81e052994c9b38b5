"""Scene datatype, WOMD reading/writing, cache, synthetic scenes."""

from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals, collate

__all__ = ["AgentTracks", "MapPolylines", "Scenario", "TrafficSignals", "collate"]
