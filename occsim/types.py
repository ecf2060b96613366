"""WOMD's enumerations, named once and used everywhere.

The integer codes are WOMD's own (``scenario.proto`` and ``map.proto``), so a
value read from a dataset means what it means in the protos.
"""

from __future__ import annotations

from enum import IntEnum


class ObjectType(IntEnum):
    """``Track.ObjectType``."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class MapKind(IntEnum):
    """Which ``MapFeature`` oneof a feature holds (occsim's code; 0 is none)."""

    NONE = 0
    LANE = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


class LaneType(IntEnum):
    """``LaneCenter.LaneType``."""

    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class RoadLineType(IntEnum):
    """``RoadLine.RoadLineType``, also the type of a lane's boundary segment."""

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
    """``RoadEdge.RoadEdgeType``."""

    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class SignalState(IntEnum):
    """``TrafficSignalLaneState.State``."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


class Difficulty(IntEnum):
    """``RequiredPrediction.DifficultyLevel``."""

    NONE = 0
    LEVEL_1 = 1
    LEVEL_2 = 2
