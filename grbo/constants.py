"""Constants of the WOMD layout and of the motion tokenization (one place for all of them)."""

from __future__ import annotations

from enum import IntEnum

NUM_STEPS = 91  # 10 Hz grid of a WOMD scenario: 1.1 s of history incl. the current step, 8 s future
CURRENT_INDEX = 10  # index of the current step
DT = 0.1  # seconds per step
NUM_FUTURE_STEPS = NUM_STEPS - CURRENT_INDEX - 1  # 80
STEPS_PER_TOKEN = 5  # one motion token = 0.5 s
NUM_TOKEN_SLOTS = (NUM_STEPS - 1) // STEPS_PER_TOKEN  # 18 slots at indices 5, 10, ..., 90
NUM_HISTORY_SLOTS = 2  # slots at indices 5 and 10
NUM_FUTURE_TOKENS = NUM_TOKEN_SLOTS - NUM_HISTORY_SLOTS  # 16 generated tokens = 80 steps
WOSAC_ROLLOUTS = 32


class AgentKind(IntEnum):
    """Agent type (WOMD ``object_type`` minus one; UNSET maps to OTHER)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3


NUM_TOKEN_TYPES = 3  # vehicle, pedestrian, cyclist have vocabularies; OTHER uses the vehicle one


class MapKind(IntEnum):
    """Kind of a map polyline (the WOMD ``MapFeature`` oneof)."""

    LANE = 0
    ROAD_LINE = 1
    ROAD_EDGE = 2
    CROSSWALK = 3
    SPEED_BUMP = 4
    DRIVEWAY = 5
    STOP_SIGN = 6


class LaneType(IntEnum):
    """WOMD ``LaneCenter.LaneType``."""

    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class RoadLineType(IntEnum):
    """WOMD ``RoadLine.RoadLineType``."""

    UNKNOWN = 0
    BROKEN_SINGLE_WHITE = 1
    SOLID_SINGLE_WHITE = 2
    SOLID_DOUBLE_WHITE = 3
    BROKEN_SINGLE_YELLOW = 4
    BROKEN_DOUBLE_YELLOW = 5
    SOLID_SINGLE_YELLOW = 6
    SOLID_DOUBLE_YELLOW = 7
    PASSING_DOUBLE_YELLOW = 8


class RoadEdgeType(IntEnum):
    """WOMD ``RoadEdge.RoadEdgeType``."""

    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class SignalState(IntEnum):
    """WOMD ``TrafficSignalLaneState.State``; only ARROW_STOP and STOP count as red for WOSAC."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


RED_SIGNAL_STATES = (SignalState.ARROW_STOP, SignalState.STOP)


class LinkKind(IntEnum):
    """Relation between two map polylines (``MapPolylines.links``)."""

    SUCCESSOR = 0  # lane -> one of its exit lanes
    LEFT_NEIGHBOR = 1
    RIGHT_NEIGHBOR = 2
    STOP_SIGN_CONTROLS = 3  # stop sign polyline -> a lane it controls


# Canonical boxes (length, width) used for motion tokens and matching, per token type.
CANONICAL_BOX = {0: (4.8, 2.0), 1: (1.0, 1.0), 2: (2.0, 1.0)}

# ModelConfig.edge_table_size / RolloutEngine(edge_table_size=...): read the relative edge
# embeddings from lookup tables verified against the exact ones (0 = exact, N > 0 = N points)
AUTO_TABLE = -1


def is_edge_table_size(n: int) -> bool:
    """A valid edge_table_size: 0 (exact), AUTO_TABLE or a table of N >= 2 points."""
    return n in (0, AUTO_TABLE) or n >= 2
