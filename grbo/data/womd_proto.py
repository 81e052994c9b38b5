"""The WOMD protobuf schema (``Scenario``, map features, ``SimAgentsChallengeSubmission``), built in
code as ``FileDescriptorProto`` s, so no ``.proto`` compiler and no TensorFlow are needed.

Field numbers and types follow waymo-open-dataset's ``scenario.proto``, ``map.proto`` and
``sim_agents_submission.proto`` (package ``waymo.open_dataset``). Only the fields grbo uses are
declared; every other field (lidar, camera tokens, fields of future versions) is kept by the
parser as an unknown field, so parsing never fails on them.

Two schemas are built in a private descriptor pool (they never clash with an installed official
package):

- the typed one (``Scenario``, ``MapFeature``, ``SimAgentsChallengeSubmission`` ...), for users
  and the writer;
- a *raw view* (``RawScenario``) with identical wire numbers in which the two bulky repeated
  messages, ``Track.states`` (``ObjectState``) and the polylines / polygons (``MapPoint``), are
  declared ``repeated bytes``. The reader parses with it and decodes those byte strings in bulk
  with numpy (``grbo.data.womd``), which is many times faster than touching each field in Python.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
OPT, REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
DOUBLE, FLOAT, INT32, INT64, BOOL, STRING, BYTES = (
    _F.TYPE_DOUBLE,
    _F.TYPE_FLOAT,
    _F.TYPE_INT32,
    _F.TYPE_INT64,
    _F.TYPE_BOOL,
    _F.TYPE_STRING,
    _F.TYPE_BYTES,
)
MSG, ENUM = _F.TYPE_MESSAGE, _F.TYPE_ENUM

PACKAGE = "waymo.open_dataset"

# name -> values, for enums nested in a message (key "Message.Enum").
_ENUMS: dict[str, list[tuple[str, int]]] = {
    "Track.ObjectType": [
        ("TYPE_UNSET", 0),
        ("TYPE_VEHICLE", 1),
        ("TYPE_PEDESTRIAN", 2),
        ("TYPE_CYCLIST", 3),
        ("TYPE_OTHER", 4),
    ],
    "RequiredPrediction.DifficultyLevel": [("NONE", 0), ("LEVEL_1", 1), ("LEVEL_2", 2)],
    "TrafficSignalLaneState.State": [
        ("LANE_STATE_UNKNOWN", 0),
        ("LANE_STATE_ARROW_STOP", 1),
        ("LANE_STATE_ARROW_CAUTION", 2),
        ("LANE_STATE_ARROW_GO", 3),
        ("LANE_STATE_STOP", 4),
        ("LANE_STATE_CAUTION", 5),
        ("LANE_STATE_GO", 6),
        ("LANE_STATE_FLASHING_STOP", 7),
        ("LANE_STATE_FLASHING_CAUTION", 8),
    ],
    "LaneCenter.LaneType": [
        ("TYPE_UNDEFINED", 0),
        ("TYPE_FREEWAY", 1),
        ("TYPE_SURFACE_STREET", 2),
        ("TYPE_BIKE_LANE", 3),
    ],
    "RoadLine.RoadLineType": [
        ("TYPE_UNKNOWN", 0),
        ("TYPE_BROKEN_SINGLE_WHITE", 1),
        ("TYPE_SOLID_SINGLE_WHITE", 2),
        ("TYPE_SOLID_DOUBLE_WHITE", 3),
        ("TYPE_BROKEN_SINGLE_YELLOW", 4),
        ("TYPE_BROKEN_DOUBLE_YELLOW", 5),
        ("TYPE_SOLID_SINGLE_YELLOW", 6),
        ("TYPE_SOLID_DOUBLE_YELLOW", 7),
        ("TYPE_PASSING_DOUBLE_YELLOW", 8),
    ],
    "RoadEdge.RoadEdgeType": [
        ("TYPE_UNKNOWN", 0),
        ("TYPE_ROAD_EDGE_BOUNDARY", 1),
        ("TYPE_ROAD_EDGE_MEDIAN", 2),
    ],
    "SimAgentsChallengeSubmission.SubmissionType": [("UNKNOWN", 0), ("SIM_AGENTS_SUBMISSION", 1)],
}

# Fields: (name, number, label, type, type name for messages / enums or None, packed, oneof).
# "@" in a type name stands for the point message (MapPoint, or bytes in the raw view) and "%" for
# the object state message (ObjectState, or bytes in the raw view).
_MAP_MESSAGES: dict[str, list[tuple]] = {
    "MapPoint": [("x", 1, OPT, DOUBLE, None), ("y", 2, OPT, DOUBLE, None), ("z", 3, OPT, DOUBLE, None)],
    "TrafficSignalLaneState": [
        ("lane", 1, OPT, INT64, None),
        ("state", 2, OPT, ENUM, "TrafficSignalLaneState.State"),
        ("stop_point", 3, OPT, MSG, "MapPoint"),
    ],
    "BoundarySegment": [
        ("lane_start_index", 1, OPT, INT32, None),
        ("lane_end_index", 2, OPT, INT32, None),
        ("boundary_feature_id", 3, OPT, INT64, None),
        ("boundary_type", 4, OPT, ENUM, "RoadLine.RoadLineType"),
    ],
    "LaneNeighbor": [
        ("feature_id", 1, OPT, INT64, None),
        ("self_start_index", 2, OPT, INT32, None),
        ("self_end_index", 3, OPT, INT32, None),
        ("neighbor_start_index", 4, OPT, INT32, None),
        ("neighbor_end_index", 5, OPT, INT32, None),
        ("boundaries", 6, REP, MSG, "BoundarySegment"),
    ],
    "LaneCenter": [
        ("speed_limit_mph", 1, OPT, DOUBLE, None),
        ("type", 2, OPT, ENUM, "LaneCenter.LaneType"),
        ("interpolating", 3, OPT, BOOL, None),
        ("polyline", 8, REP, MSG, "@"),
        ("entry_lanes", 9, REP, INT64, None, True),
        ("exit_lanes", 10, REP, INT64, None, True),
        ("left_neighbors", 11, REP, MSG, "LaneNeighbor"),
        ("right_neighbors", 12, REP, MSG, "LaneNeighbor"),
        ("left_boundaries", 13, REP, MSG, "BoundarySegment"),
        ("right_boundaries", 14, REP, MSG, "BoundarySegment"),
    ],
    "RoadEdge": [("type", 1, OPT, ENUM, "RoadEdge.RoadEdgeType"), ("polyline", 2, REP, MSG, "@")],
    "RoadLine": [("type", 1, OPT, ENUM, "RoadLine.RoadLineType"), ("polyline", 2, REP, MSG, "@")],
    "StopSign": [("lane", 1, REP, INT64, None), ("position", 2, OPT, MSG, "MapPoint")],
    "Crosswalk": [("polygon", 1, REP, MSG, "@")],
    "SpeedBump": [("polygon", 1, REP, MSG, "@")],
    "Driveway": [("polygon", 1, REP, MSG, "@")],
    "MapFeature": [
        ("id", 1, OPT, INT64, None),
        ("lane", 3, OPT, MSG, "LaneCenter", False, 0),
        ("road_line", 4, OPT, MSG, "RoadLine", False, 0),
        ("road_edge", 5, OPT, MSG, "RoadEdge", False, 0),
        ("stop_sign", 7, OPT, MSG, "StopSign", False, 0),
        ("crosswalk", 8, OPT, MSG, "Crosswalk", False, 0),
        ("speed_bump", 9, OPT, MSG, "SpeedBump", False, 0),
        ("driveway", 10, OPT, MSG, "Driveway", False, 0),
    ],
}
_ONEOFS = {"MapFeature": ["feature_data"]}

_SCENARIO_MESSAGES: dict[str, list[tuple]] = {
    "ObjectState": [
        ("center_x", 2, OPT, DOUBLE, None),
        ("center_y", 3, OPT, DOUBLE, None),
        ("center_z", 4, OPT, DOUBLE, None),
        ("length", 5, OPT, FLOAT, None),
        ("width", 6, OPT, FLOAT, None),
        ("height", 7, OPT, FLOAT, None),
        ("heading", 8, OPT, FLOAT, None),
        ("velocity_x", 9, OPT, FLOAT, None),
        ("velocity_y", 10, OPT, FLOAT, None),
        ("valid", 11, OPT, BOOL, None),
    ],
    "Track": [
        ("id", 1, OPT, INT32, None),
        ("object_type", 2, OPT, ENUM, "Track.ObjectType"),
        ("states", 3, REP, MSG, "%"),
    ],
    "DynamicMapState": [("lane_states", 1, REP, MSG, "TrafficSignalLaneState")],
    "RequiredPrediction": [
        ("track_index", 1, OPT, INT32, None),
        ("difficulty", 2, OPT, ENUM, "RequiredPrediction.DifficultyLevel"),
    ],
    "Scenario": [
        ("timestamps_seconds", 1, REP, DOUBLE, None),
        ("tracks", 2, REP, MSG, "Track"),
        ("objects_of_interest", 4, REP, INT32, None),
        ("scenario_id", 5, OPT, STRING, None),
        ("sdc_track_index", 6, OPT, INT32, None),
        ("dynamic_map_states", 7, REP, MSG, "DynamicMapState"),
        ("map_features", 8, REP, MSG, "MapFeature"),
        ("current_time_index", 10, OPT, INT32, None),
        ("tracks_to_predict", 11, REP, MSG, "RequiredPrediction"),
    ],
}

_SUBMISSION_MESSAGES: dict[str, list[tuple]] = {
    "SimulatedTrajectory": [
        ("center_x", 2, REP, FLOAT, None, True),
        ("center_y", 3, REP, FLOAT, None, True),
        ("center_z", 4, REP, FLOAT, None, True),
        ("heading", 5, REP, FLOAT, None, True),
        ("object_id", 6, OPT, INT32, None),
    ],
    "JointScene": [("simulated_trajectories", 1, REP, MSG, "SimulatedTrajectory")],
    "ScenarioRollouts": [("scenario_id", 1, OPT, STRING, None), ("joint_scenes", 2, REP, MSG, "JointScene")],
    "SimAgentsChallengeSubmission": [
        ("scenario_rollouts", 1, REP, MSG, "ScenarioRollouts"),
        ("submission_type", 2, OPT, ENUM, "SimAgentsChallengeSubmission.SubmissionType"),
        ("account_name", 3, OPT, STRING, None),
        ("unique_method_name", 4, OPT, STRING, None),
        ("authors", 5, REP, STRING, None),
        ("affiliation", 6, OPT, STRING, None),
        ("description", 7, OPT, STRING, None),
        ("method_link", 8, OPT, STRING, None),
        ("uses_lidar_data", 9, OPT, BOOL, None),
        ("uses_camera_data", 10, OPT, BOOL, None),
        ("uses_public_model_pretraining", 11, OPT, BOOL, None),
        ("num_model_parameters", 12, OPT, STRING, None),
        ("public_model_names", 13, REP, STRING, None),
        ("acknowledge_complies_with_closed_loop_requirement", 14, OPT, BOOL, None),
    ],
}


def _message(package: str, name: str, fields: list[tuple], raw: bool) -> descriptor_pb2.DescriptorProto:
    msg = descriptor_pb2.DescriptorProto(name=name)
    for oneof in _ONEOFS.get(name, []):
        msg.oneof_decl.add(name=oneof)
    for enum_key, values in _ENUMS.items():
        owner, enum_name = enum_key.split(".")
        if owner == name:
            enum = msg.enum_type.add(name=enum_name)
            for vname, number in values:
                enum.value.add(name=vname, number=number)
    for spec in fields:
        fname, number, label, ftype, type_name = spec[:5]
        packed = len(spec) > 5 and spec[5]
        f = msg.field.add(name=fname, number=number, label=label, type=ftype)
        if type_name in ("@", "%"):
            if raw:
                f.type = BYTES
                type_name = None
            else:
                type_name = "MapPoint" if type_name == "@" else "ObjectState"
        if type_name:
            f.type_name = f".{package}.{type_name}"
        if packed:
            f.options.packed = True
        if len(spec) > 6:
            f.oneof_index = spec[6]
    return msg


def _file(
    name: str, package: str, groups: list[dict[str, list[tuple]]], raw: bool
) -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=name, package=package, syntax="proto2")
    for group in groups:
        for mname, fields in group.items():
            fdp.message_type.append(_message(package, mname, fields, raw))
    return fdp


def _get_class(pool: descriptor_pool.DescriptorPool, full_name: str) -> type:
    desc = pool.FindMessageTypeByName(full_name)
    if hasattr(message_factory, "GetMessageClass"):
        return message_factory.GetMessageClass(desc)
    return message_factory.MessageFactory(pool).GetPrototype(desc)  # protobuf < 4.22


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file("grbo/womd/scenario.proto", PACKAGE, [_MAP_MESSAGES, _SCENARIO_MESSAGES], raw=False))
_POOL.Add(_file("grbo/womd/sim_agents_submission.proto", PACKAGE, [_SUBMISSION_MESSAGES], raw=False))
RAW_PACKAGE = "grbo.womd_raw"
_POOL.Add(_file("grbo/womd/scenario_raw.proto", RAW_PACKAGE, [_MAP_MESSAGES, _SCENARIO_MESSAGES], raw=True))

Scenario = _get_class(_POOL, f"{PACKAGE}.Scenario")
Track = _get_class(_POOL, f"{PACKAGE}.Track")
ObjectState = _get_class(_POOL, f"{PACKAGE}.ObjectState")
MapFeature = _get_class(_POOL, f"{PACKAGE}.MapFeature")
MapPoint = _get_class(_POOL, f"{PACKAGE}.MapPoint")
DynamicMapState = _get_class(_POOL, f"{PACKAGE}.DynamicMapState")
TrafficSignalLaneState = _get_class(_POOL, f"{PACKAGE}.TrafficSignalLaneState")
SimulatedTrajectory = _get_class(_POOL, f"{PACKAGE}.SimulatedTrajectory")
JointScene = _get_class(_POOL, f"{PACKAGE}.JointScene")
ScenarioRollouts = _get_class(_POOL, f"{PACKAGE}.ScenarioRollouts")
SimAgentsChallengeSubmission = _get_class(_POOL, f"{PACKAGE}.SimAgentsChallengeSubmission")

RawScenario = _get_class(_POOL, f"{RAW_PACKAGE}.Scenario")
"""``Scenario`` with ``Track.states`` and all polylines / polygons as ``repeated bytes``."""
RawTrack = _get_class(_POOL, f"{RAW_PACKAGE}.Track")
RawMapFeature = _get_class(_POOL, f"{RAW_PACKAGE}.MapFeature")

SIM_AGENTS_SUBMISSION = 1

__all__ = [
    "Scenario",
    "Track",
    "ObjectState",
    "MapFeature",
    "MapPoint",
    "DynamicMapState",
    "TrafficSignalLaneState",
    "SimulatedTrajectory",
    "JointScene",
    "ScenarioRollouts",
    "SimAgentsChallengeSubmission",
    "RawScenario",
    "RawTrack",
    "RawMapFeature",
    "SIM_AGENTS_SUBMISSION",
]
