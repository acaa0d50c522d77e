"""JSON schemas of every channel a session records.

Foxglove recognises a channel by its schema *name* (``foxglove.LocationFix`` → Map panel,
``foxglove.SceneUpdate`` / ``foxglove.PoseInFrame`` → 3D, ``foxglove.GeoJSON``, ``foxglove.Log``)
and reads the JSON fields its well-known schemas define; the schemas below follow those field
layouts. fieldnav's own records (``fieldnav.*``) are the typed messages of
:mod:`fieldnav.core.messages`, stored whole so that a replay gets back exactly what the pipeline saw.
Non-finite floats are stored as ``null`` (JSON has no NaN).
"""

from __future__ import annotations

NUM = {"type": "number"}
NUM_OR_NULL = {"type": ["number", "null"]}
INT = {"type": "integer"}
STR = {"type": "string"}
BOOL = {"type": "boolean"}


def _obj(props: dict, required: list[str] | None = None, title: str | None = None) -> dict:
    out = {"type": "object", "properties": props, "required": list(props) if required is None else required}
    if title:
        out["title"] = title
    return out


def _arr(items: dict, n: int | None = None) -> dict:
    out = {"type": "array", "items": items}
    if n is not None:
        out["minItems"] = out["maxItems"] = n
    return out


TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
            title="time")
DURATION = _obj({"sec": INT, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, title="duration")
VEC3 = _obj({"x": NUM, "y": NUM, "z": NUM}, title="foxglove.Vector3")
QUAT = _obj({"x": NUM, "y": NUM, "z": NUM, "w": NUM}, title="foxglove.Quaternion")
POSE = _obj({"position": VEC3, "orientation": QUAT}, title="foxglove.Pose")
COLOR = _obj({"r": NUM, "g": NUM, "b": NUM, "a": NUM}, title="foxglove.Color")
KV = _obj({"key": STR, "value": STR}, title="foxglove.KeyValuePair")
POINT3 = _obj({"x": NUM, "y": NUM, "z": NUM}, title="foxglove.Point3")

FOXGLOVE: dict[str, dict] = {
    "foxglove.LocationFix": _obj({
        "timestamp": TIME, "frame_id": STR, "latitude": NUM, "longitude": NUM, "altitude": NUM,
        "position_covariance": _arr(NUM, 9), "position_covariance_type": {"enum": [0, 1, 2, 3]},
        "color": COLOR,
    }, required=["timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                 "position_covariance_type"]),
    "foxglove.PoseInFrame": _obj({"timestamp": TIME, "frame_id": STR, "pose": POSE}),
    "foxglove.GeoJSON": _obj({"geojson": STR}),
    "foxglove.Log": _obj({"timestamp": TIME, "level": {"enum": [0, 1, 2, 3, 4, 5]}, "message": STR, "name": STR,
                          "file": STR, "line": {"type": "integer", "minimum": 0}}),
    "foxglove.SceneUpdate": _obj({
        "deletions": _arr(_obj({"timestamp": TIME, "type": {"enum": [0, 1]}, "id": STR})),
        "entities": _arr(_obj({
            "timestamp": TIME, "frame_id": STR, "id": STR, "lifetime": DURATION, "frame_locked": BOOL,
            "metadata": _arr(KV), "arrows": _arr({"type": "object"}), "spheres": _arr({"type": "object"}),
            "cylinders": _arr({"type": "object"}), "triangles": _arr({"type": "object"}),
            "models": _arr({"type": "object"}),
            "cubes": _arr(_obj({"pose": POSE, "size": VEC3, "color": COLOR})),
            "lines": _arr(_obj({"type": {"enum": [0, 1, 2]}, "pose": POSE, "thickness": NUM, "scale_invariant": BOOL,
                                "points": _arr(POINT3), "color": COLOR, "colors": _arr(COLOR),
                                "indices": _arr({"type": "integer", "minimum": 0})})),
            "texts": _arr(_obj({"pose": POSE, "billboard": BOOL, "font_size": NUM, "scale_invariant": BOOL,
                                "color": COLOR, "text": STR})),
        })),
    }),
}

_VEC = _arr(NUM, 3)
_VEC_OR_NULL = {"type": ["array", "null"], "items": NUM, "minItems": 3, "maxItems": 3}
_RANGE = _obj({"anchor_id": STR, "range": NUM_OR_NULL, "quality": INT, "anchor": _VEC_OR_NULL})

FIELDNAV: dict[str, dict] = {
    "fieldnav.ImuSample": _obj({"t": NUM, "acc": _VEC, "gyr": _VEC, "mag": _VEC_OR_NULL,
                                "quat": {"type": ["array", "null"], "items": NUM, "minItems": 4, "maxItems": 4},
                                "counter": {"type": ["integer", "null"]}, "t_device": NUM_OR_NULL}),
    "fieldnav.GnssFix": _obj({"t": NUM, "lat": NUM, "lon": NUM, "height": NUM, "h_acc": NUM_OR_NULL, "fix_type": INT,
                              "num_sv": INT, "t_device": NUM_OR_NULL}),
    "fieldnav.UwbRanges": _obj({"t": NUM, "ranges": _arr(_RANGE), "t_device": NUM_OR_NULL}),
    "fieldnav.UwbPosition": _obj({"t": NUM, "e": NUM, "n": NUM, "u": NUM, "quality": INT, "sigma": NUM_OR_NULL,
                                  "source": STR}),
    "fieldnav.GroundTruth": _obj({"t": NUM, "e": NUM, "n": NUM, "psi": NUM, "indoor": BOOL}),
    "fieldnav.Step": _obj({"t": NUM, "length": NUM, "psi": NUM, "amplitude": NUM, "index": INT,
                           "t_detected": NUM_OR_NULL}),
    "fieldnav.Estimate": _obj({"t": NUM, "estimator": STR, "e": NUM, "n": NUM, "cov": _arr(NUM, 3),
                               "psi": NUM_OR_NULL, "status": STR}),
    "fieldnav.Gating": _obj({"t": NUM, "estimator": STR, "source": STR,
                             "decision": {"enum": ["accepted", "rejected", "projected"]}, "reason": STR,
                             "nis": NUM_OR_NULL, "extra": {"type": "object", "additionalProperties": NUM_OR_NULL}}),
    "fieldnav.Error": _obj({"timestamp": TIME, "t": NUM, "estimator": STR, "error": NUM}),
    "fieldnav.RawBytes": _obj({"t": NUM, "device": STR, "data_base64": STR}),
}

SCHEMAS: dict[str, dict] = {**FOXGLOVE, **FIELDNAV}
