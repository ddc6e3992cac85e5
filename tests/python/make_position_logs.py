"""Writes small drive logs with positions, with the official writers, for tests/positions.rs:
mcap-ros2-support's Writer for sensor_msgs/NavSatFix, nav_msgs/Odometry and
geometry_msgs/PoseStamped beside ROS 2 CompressedImage frames, foxglove-sdk's MCAP writer
for foxglove.LocationFix beside foxglove.CompressedImage frames, and the damaged or
inconsistent position topics a robot log can have.

The images are the sample drive's first N frames (sample_logs/); the route is a straight
line, STEP metres per frame, at a bearing of 60 degrees from north, from ORIGIN. Also
writes truth.json: every log's fixes as written (stamp, latitude, longitude or x, y), for
the independent checks of check_positions.py.

    python make_position_logs.py OUT_DIR
"""

import glob
import json
import math
import os
import sys

import numpy as np
from mcap_ros2.writer import Writer

N = 24
FPS = 10
STEP = 3.85
BEARING = math.radians(60.0)  # from north, clockwise: east-north-east
ORIGIN = (47.3769, 8.5417, 408.0)
REF_START = 1_700_000_000_000_000_000
QRY_START = 1_710_000_000_000_000_000
GNSS_PERIOD = 200_000_000  # 5 Hz
GNSS_OFFSET = 37_000_000

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.normpath(os.path.join(HERE, "..", ".."))

IMAGE_MSGDEF = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
HEADER_DEFS = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
NAVSATFIX_MSGDEF = """std_msgs/Header header
NavSatStatus status
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 position_covariance_type
================================================================================
MSG: sensor_msgs/NavSatStatus
int8 status
uint16 service
""" + HEADER_DEFS
POSE_DEFS = """================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
POSESTAMPED_MSGDEF = """std_msgs/Header header
geometry_msgs/Pose pose
""" + HEADER_DEFS + POSE_DEFS
ODOMETRY_MSGDEF = """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""" + HEADER_DEFS + POSE_DEFS + """================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/TwistWithCovariance
geometry_msgs/Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def enu_to_geodetic(e, n):
    """Latitude, longitude of east-north metres about ORIGIN (pyproj, through ECEF)."""
    from pyproj import Transformer

    lat0, lon0, alt0 = ORIGIN
    t = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x0, y0, z0 = t.transform(lon0, lat0, alt0)
    la, lo = math.radians(lat0), math.radians(lon0)
    e, n = np.asarray(e, float), np.asarray(n, float)
    dx = -math.sin(lo) * e - math.sin(la) * math.cos(lo) * n
    dy = math.cos(lo) * e - math.sin(la) * math.sin(lo) * n
    dz = math.cos(la) * n
    lon, lat, _ = t.transform(x0 + dx, y0 + dy, z0 + dz, direction="INVERSE")
    return np.asarray(lat), np.asarray(lon)


def jpegs(sub):
    files = sorted(glob.glob(os.path.join(REPO, "sample_logs", sub, "*.jpg")))[:N]
    return [open(f, "rb").read() for f in files]


def stamp(t):
    return {"sec": int(t) // 1_000_000_000, "nanosec": int(t) % 1_000_000_000}


def place(t, start, offset_m):
    """Metres along the route at time t, and east, north."""
    s = (t - start) / 1e9 * FPS * STEP + offset_m
    return s, s * math.sin(BEARING), s * math.cos(BEARING)


def fix_times(start, first=-1, last=None):
    last = N if last is None else last
    return [start + GNSS_OFFSET + k * GNSS_PERIOD for k in range(first, last // 2 + 2)]


def ros_log(path, images, start, extra):
    """Images at FPS and the `extra` messages: (log_time, topic, msgdef name, msgdef, msg)."""
    events = [(start + i * (1_000_000_000 // FPS), "/camera", "sensor_msgs/msg/CompressedImage", IMAGE_MSGDEF,
               {"header": {"stamp": stamp(start + i * 100_000_000), "frame_id": "camera"}, "format": "jpeg",
                "data": b}) for i, b in enumerate(images)]
    events += extra
    if not isinstance(extra, Unsorted):
        events.sort(key=lambda e: e[0])
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {}
        for t, topic, name, msgdef, msg in events:
            if name not in schemas:
                schemas[name] = w.register_msgdef(name, msgdef)
            w.write_message(topic, schemas[name], msg, log_time=t, publish_time=t)
        w.finish()


class Unsorted(list):
    """Extra messages written in the order given (after the images)."""

    unsorted = True


def navsatfix(t, lat, lon, status=0):
    return {"header": {"stamp": stamp(t), "frame_id": "gnss"}, "status": {"status": status, "service": 1},
            "latitude": float(lat), "longitude": float(lon), "altitude": ORIGIN[2],
            "position_covariance": [0.0] * 9, "position_covariance_type": 0}


def pose(x, y, yaw):
    return {"position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    ref, qry = jpegs("reference"), jpegs("query")
    truth = {}

    def gnss(start, offset_m, times=None):
        times = fix_times(start) if times is None else times
        e = [place(t, start, offset_m)[1] for t in times]
        n = [place(t, start, offset_m)[2] for t in times]
        lat, lon = enu_to_geodetic(e, n)
        return times, lat, lon

    # GNSS on both (the query 1.1 m further along), NavSatFix in CDR.
    for name, images, start, offset in (("ref_gnss", ref, REF_START, 0.0), ("qry_gnss", qry, QRY_START, 1.1)):
        times, lat, lon = gnss(start, offset)
        extra = [(t, "/gnss", "sensor_msgs/msg/NavSatFix", NAVSATFIX_MSGDEF, navsatfix(t, a, o))
                 for t, a, o in zip(times, lat, lon)]
        ros_log(os.path.join(out, name + ".mcap"), images, start, extra)
        truth[name] = {"stamps": times, "latitude": list(lat), "longitude": list(lon)}

    # The query's fixes as foxglove.LocationFix protobuf, beside foxglove.CompressedImage.
    import foxglove
    from foxglove.messages import CompressedImage, LocationFix, Timestamp

    path = os.path.join(out, "qry_locationfix.mcap")
    if os.path.exists(path):
        os.remove(path)
    times, lat, lon = gnss(QRY_START, 1.1)
    with foxglove.open_mcap(path, allow_overwrite=True):
        events = [(QRY_START + i * 100_000_000, 0, i) for i in range(N)] + [(t, 1, k) for k, t in enumerate(times)]
        for t, kind, k in sorted(events):
            ts = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
            if kind == 0:
                foxglove.log("/camera", CompressedImage(timestamp=ts, frame_id="camera", data=qry[k], format="jpeg"),
                             log_time=t)
            else:
                foxglove.log("/fix", LocationFix(timestamp=ts, frame_id="gnss", latitude=float(lat[k]),
                                                 longitude=float(lon[k]), altitude=ORIGIN[2]), log_time=t)

    # Local poses: the reference's PoseStamped and the query's Odometry in "map"; the
    # query's Odometry in "odom" (another frame).
    def local(start, offset, topic, kind, frame):
        extra = []
        for t in fix_times(start):
            _, e, n = place(t, start, offset)
            yaw = math.pi / 2 - BEARING
            if kind == "pose":
                msg = {"header": {"stamp": stamp(t), "frame_id": frame}, "pose": pose(e, n, yaw)}
                extra.append((t, topic, "geometry_msgs/msg/PoseStamped", POSESTAMPED_MSGDEF, msg))
            else:
                msg = {"header": {"stamp": stamp(t), "frame_id": frame}, "child_frame_id": "base_link",
                       "pose": {"pose": pose(e, n, yaw), "covariance": [0.0] * 36},
                       "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                           "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                 "covariance": [0.0] * 36}}
                extra.append((t, topic, "nav_msgs/msg/Odometry", ODOMETRY_MSGDEF, msg))
        return extra

    ros_log(os.path.join(out, "ref_pose.mcap"), ref, REF_START, local(REF_START, 0.0, "/pose", "pose", "map"))
    ros_log(os.path.join(out, "qry_odom.mcap"), qry, QRY_START, local(QRY_START, 1.1, "/pose", "odom", "map"))
    ros_log(os.path.join(out, "qry_odom_other_frame.mcap"), qry, QRY_START,
            local(QRY_START, 1.1, "/pose", "odom", "odom"))

    # Damaged GNSS: every fix NO_FIX; some NaN and out-of-range; fixes out of time order;
    # fixes for the first half of the drive only.
    times, lat, lon = gnss(QRY_START, 1.1)
    fx = lambda t, a, o, s=0: (t, "/gnss", "sensor_msgs/msg/NavSatFix", NAVSATFIX_MSGDEF, navsatfix(t, a, o, s))
    ros_log(os.path.join(out, "qry_nofix.mcap"), qry, QRY_START, [fx(t, a, o, -1) for t, a, o in zip(times, lat, lon)])
    bad = [fx(t, a, o) for t, a, o in zip(times, lat, lon)]
    bad[3] = fx(times[3], float("nan"), lon[3])
    bad[5] = fx(times[5], 95.0, lon[5])
    ros_log(os.path.join(out, "qry_nan.mcap"), qry, QRY_START, bad)
    shuffled = Unsorted(fx(t, a, o) for t, a, o in zip(times, lat, lon))
    shuffled[2], shuffled[4] = shuffled[4], shuffled[2]
    ros_log(os.path.join(out, "qry_backwards.mcap"), qry, QRY_START, shuffled)
    half = [fx(t, a, o) for t, a, o in zip(times, lat, lon) if t < QRY_START + (N // 2) * 100_000_000]
    ros_log(os.path.join(out, "qry_partial.mcap"), qry, QRY_START, half)

    # A CSV lacking a column.
    with open(os.path.join(out, "missing_column.csv"), "w") as f:
        f.write("frame,latitude\n0,47.0\n")
    with open(os.path.join(out, "truth.json"), "w") as f:
        json.dump({"origin": ORIGIN, "logs": truth, "step": STEP, "fps": FPS}, f)


if __name__ == "__main__":
    main()
