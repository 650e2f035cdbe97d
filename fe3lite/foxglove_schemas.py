"""JSON schemas of every channel in a trajectory log, in one place.

Two kinds:

- Foxglove's well-known schemas ``foxglove.SceneUpdate`` and ``foxglove.FrameTransforms``
  (3-D panel) and ``foxglove.LocationFix`` (Map panel), transcribed from the ``jsonschema`` directory of
  foxglove-sdk (same titles, fields, types and ``required`` lists; the optional lineage
  fields are left out). Foxglove Studio recognises a channel by the schema *name*, so these
  channels render without plugins. The JSON encoding writes times as ``{sec, nsec}``, enums
  as integers, and every primitive list of a ``SceneEntity`` (empty when unused).
- fe3lite's own raw-number channels (``fe3lite.TrackSegment``: the samples of a stretch of
  flight as columns, one array per ``TrackSample`` field; ``fe3lite.ScenarioInfo``,
  ``fe3lite.Event``, ``fe3lite.Outcome``; with K > 1 intruders ``fe3lite.IntruderSegment``,
  every intruder over a TrackSegment's samples). The sample's columns come from
  ``layout.STATE`` and ``layout.INTRUDER`` so that names, units and meanings are declared once.

``SCHEMAS`` maps schema name -> schema dict; the writer registers these exact dicts in the
file, and the tests validate every message against them with ``jsonschema``.
"""

from .layout import INTRUDER, STATE

# ------------------------------------------------------------------ building blocks ---


def _obj(title, description, properties, required=None):
    d = {"title": title, "description": description, "type": "object", "properties": properties}
    d["required"] = list(properties) if required is None else list(required)
    return d


def _num(description):
    return {"type": "number", "description": description}


def _time(description):
    return {"type": "object", "title": "time", "description": description,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _duration(description):
    return {"type": "object", "title": "duration", "description": description,
            "properties": {"sec": {"type": "integer"},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _vector3(description):
    return _obj("foxglove.Vector3", description, {k: _num(f"{k} coordinate length") for k in "xyz"})


def _point3(description="A point representing a position in 3D space"):
    return _obj("foxglove.Point3", description, {k: _num(f"{k} coordinate position") for k in "xyz"})


def _quaternion(description="Quaternion denoting orientation in 3D space"):
    return _obj("foxglove.Quaternion", description, {k: _num(f"{k} value") for k in "xyzw"})


def _pose(description):
    return _obj("foxglove.Pose", description, {"position": _vector3("Point denoting position in 3D space"),
                                               "orientation": _quaternion()})


def _color(description="A color in RGBA format"):
    return _obj("foxglove.Color", description, {
        "r": _num("Red value between 0 and 1"), "g": _num("Green value between 0 and 1"),
        "b": _num("Blue value between 0 and 1"), "a": _num("Alpha value between 0 and 1")})


def _array(items, description):
    return {"type": "array", "items": items, "description": description}


def _enum(title, description, values):
    return {"title": title, "description": description,
            "oneOf": [{"title": name, "const": i, "description": doc} for i, (name, doc) in enumerate(values)]}


_KEY_VALUE = _obj("foxglove.KeyValuePair", "A key with its associated value",
                  {"key": {"type": "string", "description": "Key"}, "value": {"type": "string", "description": "Value"}})
_INDICES = {"type": "array", "items": {"type": "integer", "minimum": 0},
            "description": "Indices into the `points` and `colors` attribute arrays"}

_ARROW = _obj("foxglove.ArrowPrimitive", "A primitive representing an arrow", {
    "pose": _pose("Position of the arrow's tail and orientation of the arrow. Identity orientation means the arrow "
                  "points in the +x direction."),
    "shaft_length": _num("Length of the arrow shaft"), "shaft_diameter": _num("Diameter of the arrow shaft"),
    "head_length": _num("Length of the arrow head"), "head_diameter": _num("Diameter of the arrow head"),
    "color": _color("Color of the arrow")})
_CUBE = _obj("foxglove.CubePrimitive", "A primitive representing a cube or rectangular prism", {
    "pose": _pose("Position of the center of the cube and orientation of the cube"),
    "size": _vector3("Size of the cube along each axis"), "color": _color("Color of the cube")})
_SPHERE = _obj("foxglove.SpherePrimitive", "A primitive representing a sphere or ellipsoid", {
    "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
    "size": _vector3("Size (diameter) of the sphere along each axis"), "color": _color("Color of the sphere")})
_CYLINDER = _obj("foxglove.CylinderPrimitive", "A primitive representing a cylinder, elliptic cylinder, or truncated "
                 "cone", {
                     "pose": _pose("Position of the center of the cylinder and orientation of the cylinder. The flat "
                                   "face(s) are perpendicular to the z-axis."),
                     "size": _vector3("Size of the cylinder's bounding box"),
                     "bottom_scale": _num("0-1, ratio of the diameter of the cylinder's bottom face (min z) to the "
                                          "bottom of the bounding box"),
                     "top_scale": _num("0-1, ratio of the diameter of the cylinder's top face (max z) to the top of "
                                       "the bounding box"),
                     "color": _color("Color of the cylinder")})
_LINE = _obj("foxglove.LinePrimitive", "A primitive representing a series of points connected by lines", {
    "type": _enum("foxglove.LineType", "Drawing primitive to use for lines", [
        ("LINE_STRIP", "Connected line segments: 0-1, 1-2, ..., (n-1)-n"),
        ("LINE_LOOP", "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"),
        ("LINE_LIST", "Individual line segments: 0-1, 2-3, 4-5, ...")]),
    "pose": _pose("Origin of lines relative to reference frame"),
    "thickness": _num("Line thickness"),
    "scale_invariant": {"type": "boolean", "description": "Indicates whether `thickness` is a fixed size in screen "
                        "pixels (true), or specified in world coordinates and scales with distance from the camera "
                        "(false)"},
    "points": _array(_point3(), "Points along the line"),
    "color": _color("Solid color to use for the whole line. Ignored if `colors` is non-empty."),
    "colors": _array(_color(), "Per-point colors (if non-empty, must have the same length as `points`)."),
    "indices": _INDICES})
_TRIANGLES = _obj("foxglove.TriangleListPrimitive", "A primitive representing a set of triangles or a surface tiled by "
                  "triangles", {
                      "pose": _pose("Origin of triangles relative to reference frame"),
                      "points": _array(_point3(), "Vertices to use for triangles, interpreted as a list of triples"),
                      "color": _color("Solid color to use for the whole shape. Ignored if `colors` is non-empty."),
                      "colors": _array(_color(), "Per-vertex colors (if specified, must have the same length as "
                                                 "`points`)."),
                      "indices": _INDICES})
_TEXT = _obj("foxglove.TextPrimitive", "A primitive representing a text label", {
    "pose": _pose("Position of the center of the text box and orientation of the text."),
    "billboard": {"type": "boolean", "description": "Whether the text should respect `pose.orientation` (false) or "
                  "always face the camera (true)"},
    "font_size": _num("Font size (height of one line of text)"),
    "scale_invariant": {"type": "boolean", "description": "Indicates whether `font_size` is a fixed size in screen "
                        "pixels (true), or specified in world coordinates (false)"},
    "color": _color("Color of the text"),
    "text": {"type": "string", "description": "Text"}})
_MODEL = _obj("foxglove.ModelPrimitive", "A primitive representing a 3D model file loaded from an external URL or "
              "embedded data", {
                  "pose": _pose("Origin of model relative to reference frame"),
                  "scale": _vector3("Scale factor to apply to the model along each axis"),
                  "color": _color("Solid color to use for the whole model if `override_color` is true."),
                  "override_color": {"type": "boolean", "description": "Whether to use the color specified in "
                                     "`color` instead of any materials embedded in the original model."},
                  "url": {"type": "string", "description": "URL pointing to model file."},
                  "media_type": {"type": "string", "description": "Media type of embedded model"},
                  "data": {"type": "string", "contentEncoding": "base64", "description": "Embedded model."}})

PRIMITIVE_LISTS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")

_ENTITY = _obj("foxglove.SceneEntity", "A visual element in a 3D scene. An entity may be composed of multiple "
               "primitives which all share the same frame of reference.", {
                   "timestamp": _time("Timestamp of the entity"),
                   "frame_id": {"type": "string", "description": "Frame of reference"},
                   "id": {"type": "string", "description": "Identifier for the entity. A entity will replace any "
                          "prior entity on the same topic with the same `id`."},
                   "lifetime": _duration("Length of time (relative to `timestamp`) after which the entity should be "
                                         "automatically removed. Zero value indicates the entity should remain "
                                         "visible until it is replaced or deleted."),
                   "frame_locked": {"type": "boolean", "description": "Whether the entity should keep its location "
                                    "in the fixed frame (false) or follow the frame specified in `frame_id` (true)"},
                   "metadata": _array(_KEY_VALUE, "Additional user-provided metadata associated with the entity."),
                   "arrows": _array(_ARROW, "Arrow primitives"),
                   "cubes": _array(_CUBE, "Cube primitives"),
                   "spheres": _array(_SPHERE, "Sphere primitives"),
                   "cylinders": _array(_CYLINDER, "Cylinder primitives"),
                   "lines": _array(_LINE, "Line primitives"),
                   "triangles": _array(_TRIANGLES, "Triangle list primitives"),
                   "texts": _array(_TEXT, "Text primitives"),
                   "models": _array(_MODEL, "Model primitives")})
_DELETION = _obj("foxglove.SceneEntityDeletion", "Command to remove previously published entities", {
    "timestamp": _time("Timestamp of the deletion. Only matching entities earlier than this timestamp will be "
                       "deleted."),
    "type": _enum("foxglove.SceneEntityDeletionType", "Type of deletion action to perform", [
        ("MATCHING_ID", "Delete the existing entity on the same topic that has the provided `id`"),
        ("ALL", "Delete all existing entities on the same topic")]),
    "id": {"type": "string", "description": "Identifier which must match if `type` is `MATCHING_ID`."}})

SCENE_UPDATE = _obj("foxglove.SceneUpdate", "An update to the entities displayed in a 3D scene", {
    "deletions": _array(_DELETION, "Scene entities to delete"),
    "entities": _array(_ENTITY, "Scene entities to add or replace")})
SCENE_UPDATE["$comment"] = "Transcribed from foxglove-sdk schemas/jsonschema/SceneUpdate.json"

LOCATION_FIX = _obj("foxglove.LocationFix", "A navigation satellite fix for any Global Navigation Satellite System", {
    "timestamp": _time("Timestamp of the message"),
    "frame_id": {"type": "string", "description": "Frame for the sensor. Latitude and longitude readings are at the "
                 "origin of the frame."},
    "latitude": _num("Latitude in degrees"),
    "longitude": _num("Longitude in degrees"),
    "altitude": _num("Altitude in meters"),
    "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9,
                            "description": "Position covariance (m^2) defined relative to a tangential plane through "
                            "the reported position. The components are East, North, and Up (ENU), in row-major "
                            "order."},
    "position_covariance_type": _enum("foxglove.PositionCovarianceType", "If `position_covariance` is available, "
                                      "`position_covariance_type` must be set to indicate the type of covariance.", [
                                          ("UNKNOWN", "Unknown position covariance type"),
                                          ("APPROXIMATED", "Position covariance is approximated"),
                                          ("DIAGONAL_KNOWN", "Position covariance is per-axis"),
                                          ("KNOWN", "Position covariance of the fix is known")]),
    "heading": _num("Heading (yaw angle), in radians, measured clockwise from north"),
    "color": _color("Color used to visualize the location"),
}, required=("timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
             "position_covariance_type"))
LOCATION_FIX["$comment"] = "Transcribed from foxglove-sdk schemas/jsonschema/LocationFix.json"

_FRAME_TRANSFORM = _obj("foxglove.FrameTransform", "A transform between two reference frames in 3D space", {
    "timestamp": _time("Timestamp of transform"),
    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
    "translation": _vector3("Translation component of the transform"),
    "rotation": _quaternion("Rotation component of the transform")})
FRAME_TRANSFORMS = _obj("foxglove.FrameTransforms", "An array of FrameTransform messages", {
    "transforms": _array(_FRAME_TRANSFORM, "Array of transforms")})
FRAME_TRANSFORMS["$comment"] = "Transcribed from foxglove-sdk schemas/jsonschema/FrameTransforms.json"

# ------------------------------------------------------------------ fe3lite channels ---

# state columns copied verbatim into every sample (names, units and meanings from layout.STATE)
SAMPLE_STATE_COLUMNS = (
    "time_s", "own_x", "own_y", "own_alt", "intr_x", "intr_y", "intr_alt", "own_energy_j", "own_path_m",
    "dist_to_dest_m", "offset_deg", "range_m", "t_cpa_s", "d_cpa_m", "time_to_conflict_s", "agent_time_s",
    "reward", "step_energy_j", "extra_energy_j",
)
OUTCOMES = ("resolved", "nmac", "truncated", "no_conflict", "unfinished")
EVENTS = ("connected", "resolved", "nmac", "truncated", "no_conflict", "los_after", "nmac_after", "arrived")


def _nullable(description):
    return {"type": ["number", "null"], "description": description + " (null when not finite)"}


def _int(description, minimum=None):
    d = {"type": "integer", "description": description}
    if minimum is not None:
        d["minimum"] = minimum
    return d


def _str(description, enum=None):
    d = {"type": "string", "description": description}
    if enum is not None:
        d["enum"] = list(enum)
    return d


def _xyz(description):
    return {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
            "description": description + " [east, north, up] in m, scenario frame"}


_sample_props = {
    "timestamp": _time("Log time of the sample"),
    "scenario": _int("scenario index in the logged set", 0),
    "phase": _str("simulator phase (layout.Phase name)"),
    "interpolated": {"type": "boolean", "description": "true for samples of the approach before the agent "
                     "connected, which the simulator flies inside reset; they lie on the straight route legs"},
    "action": _int("action index executed in the last step (-1: none yet)", -1),
    "own_heading_deg": _num("ownship heading, deg clockwise from north"),
    "intr_heading_deg": _num("intruder heading, deg clockwise from north"),
}
for _name in SAMPLE_STATE_COLUMNS:
    _c = STATE.columns[STATE.index(_name)]
    _sample_props[_name] = _nullable(f"{_c.doc} [{_c.unit}]")

TRACK_SAMPLE = _obj("fe3lite.TrackSample", "One decision step of one scenario: ownship and intruder state, action, "
                    "time to conflict, energy (SI units, scenario frame: x east, y north, z up)", _sample_props)


def _column(item, description):
    return {"type": "array", "items": item, "description": description}


_segment_props = {
    "timestamp": _time("Log time of the segment's first sample"),
    "scenario": _int("scenario index in the logged set", 0),
    "segment": _int("segment number within the scenario (0, 1, ...); the track is their concatenation", 0),
    "samples": _int("number of samples n; every column has n entries", 0),
}
for _name, _p in _sample_props.items():
    if _name in ("timestamp", "scenario"):
        continue
    _item = {k: v for k, v in _p.items() if k != "description"}
    _segment_props[_name] = _column(_item, _p["description"])
TRACK_SEGMENT = _obj("fe3lite.TrackSegment", "Consecutive decision steps of one scenario as columns (one array per "
                     "fe3lite.TrackSample field, time order): ownship and intruder state, action, time to conflict, "
                     "energy (SI units, scenario frame: x east, y north, z up)", _segment_props)

_INTRUDER_INFO = _obj("fe3lite.IntruderInfo", "One intruder of a multi-intruder scenario", {
    "start": _xyz("origin"), "dest": _xyz("destination"),
    "airspeed": _num("commanded airspeed, m/s"),
    "side": _int("+1 it comes from the right of the ownship's route, -1 from the left"),
    "arrival_time_s": _num("time at which it reaches its destination and leaves, s"),
})

_scenario_info_props = {
    "timestamp": _time("Log time at which the scenario starts (its t = 0)"),
    "scenario": _int("scenario index in the logged set", 0),
    "batch": _int("simulator batch (chunk) the scenario ran in", 0),
    "time_base_s": _num("log time of the scenario's t = 0, s"),
    "own_start": _xyz("ownship origin"), "own_dest": _xyz("ownship destination"),
    "intr_start": _xyz("intruder origin"), "intr_dest": _xyz("intruder destination"),
    "conflict_point": _xyz("original conflict point, where the two original routes cross"),
    "wind": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2,
             "description": "constant wind [east, north], m/s"},
    "own_airspeed": _num("ownship airspeed, m/s"), "intr_airspeed": _num("intruder airspeed, m/s"),
    "side": _int("+1 intruder from the right, -1 from the left"),
    "relative_heading_deg": _nullable("relative heading of the intruder's route, deg"),
    "nmac_radius_m": _num("NMAC horizontal radius, m"), "nmac_height_m": _num("NMAC vertical half-height, m"),
    "lookahead_s": _num("conflict look-ahead, s"),
    "n_intruders": _int("intruders K (written only when K > 1; absent means 1)", 2),
    "intruders": _array(_INTRUDER_INFO, "every intruder, index order (written only when K > 1; intr_*, side and "
                        "conflict_point then describe intruder 0)"),
}
SCENARIO_INFO = _obj("fe3lite.ScenarioInfo", "Definition of one logged scenario, written when it is loaded",
                     _scenario_info_props,
                     required=[k for k in _scenario_info_props if k not in ("n_intruders", "intruders")])

# per-intruder columns of a multi-intruder sample: positions and detection from layout.INTRUDER (its names,
# units and meanings), plus the heading; the altitude and route are per scenario (fe3lite.IntruderInfo)
INTRUDER_SAMPLE_COLUMNS = ("x", "y", "heading_deg", "arrived", "range_m", "t_cpa_s", "d_cpa_m",
                           "time_to_conflict_s", "conflict")
INTRUDER_BOOL_COLUMNS = ("arrived", "conflict")
_intruder_cols = {}
for _name in INTRUDER_SAMPLE_COLUMNS:
    if _name == "heading_deg":
        _item, _doc = {"type": "number"}, "heading, deg clockwise from north"
    elif _name in INTRUDER_BOOL_COLUMNS:
        _c = INTRUDER.columns[INTRUDER.index(_name)]
        _item, _doc = {"type": "boolean"}, _c.doc.replace(" (0/1 as float)", "").replace("1: ", "true: ")
    else:
        _c = INTRUDER.columns[INTRUDER.index(_name)]
        _item, _doc = {"type": ["number", "null"]}, f"{_c.doc} [{_c.unit}] (null when not finite)"
    _intruder_cols[_name] = _column(_item, _doc)
_INTRUDER_TRACK = _obj("fe3lite.IntruderTrack", "One intruder's samples of the segment as columns", _intruder_cols)
INTRUDER_SEGMENT = _obj("fe3lite.IntruderSegment", "Every intruder of a multi-intruder scenario over the samples of "
                        "the fe3lite.TrackSegment with the same scenario and segment number (same times, same "
                        "order); the TrackSegment's intr_* columns are the primary intruder's (the pairwise view)", {
                            "timestamp": _time("Log time of the segment's first sample"),
                            "scenario": _int("scenario index in the logged set", 0),
                            "segment": _int("segment number: the TrackSegment these samples belong to", 0),
                            "samples": _int("number of samples n; every column has n entries", 0),
                            "primary": _column({"type": "integer", "minimum": 0},
                                               "the most urgent intruder at each sample (predicted conflicts "
                                               "first, soonest first, then the nearest): the one the pairwise "
                                               "intr_* columns show"),
                            "intruders": _array(_INTRUDER_TRACK, "one entry per intruder, index order"),
                        })

EVENT = _obj("fe3lite.Event", "Something that happened in one scenario", {
    "timestamp": _time("Log time of the event"),
    "scenario": _int("scenario index in the logged set", 0),
    "event": _str("what happened", EVENTS),
    "time_s": _num("scenario time of the event, s"),
    "own_x": _num("ownship east, m"), "own_y": _num("ownship north, m"),
    "intr_x": _num("intruder east, m"), "intr_y": _num("intruder north, m"),
    "time_to_conflict_s": _num("time to conflict at the event, s"),
    "primary": _int("K > 1 only: the primary intruder, whose position intr_x / intr_y are", 0),
}, required=("timestamp", "scenario", "event", "time_s", "own_x", "own_y", "intr_x", "intr_y", "time_to_conflict_s"))

_outcome_props = {
    "timestamp": _time("Log time at which the outcome was recorded"),
    "scenario": _int("scenario index in the logged set", 0),
    "outcome": _str("resolved / nmac / truncated / no_conflict (never detected) / unfinished", OUTCOMES),
    "success": {"type": "boolean", "description": "resolved and, with fly-out, no loss of separation afterwards"},
    "los_after": {"type": "boolean", "description": "separation fell below the NMAC radius after the episode"},
    "nmac_after": {"type": "boolean", "description": "an NMAC happened after the episode"},
    "steps": _int("agent decision steps", 0),
}
for _name in ("connect_time_s", "connect_tc_s", "end_time_s", "end_tc_s", "min_sep_connected_m", "min_sep_after_m",
              "extra_energy_j", "route_energy_j", "own_energy_j", "own_path_m", "arrival_time_s"):
    _c = STATE.columns[STATE.index(_name)]
    _outcome_props[_name] = _nullable(f"{_c.doc} [{_c.unit}]")
OUTCOME = _obj("fe3lite.Outcome", "Result of one scenario, written when its episode (and fly-out) is over",
               _outcome_props)

SCHEMAS = {s["title"]: s for s in (SCENE_UPDATE, LOCATION_FIX, FRAME_TRANSFORMS, TRACK_SEGMENT, SCENARIO_INFO, EVENT,
                                   OUTCOME, INTRUDER_SEGMENT)}
