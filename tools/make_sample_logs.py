"""Generate the synthetic sample drive logs in ``sample_logs/``.

Why this exists
---------------
camal needs a small drive-log pair to run end to end (tests, demos, docs)
without shipping real robot data: a *reference* traverse and a *query*
traverse of the same route under a strong condition change, plus the
ground-truth correspondence between them.  This script renders both
traverses from one seeded procedural street, so the data is tiny, free of
licence questions, and byte-identical every time it is regenerated.

The scene is a street seen by a side-looking camera that slides along it:
a long procedural row of buildings (varying widths, heights, facade colours,
window grids, doors, shopfronts, pitched roofs, side streets), a hazy
skyline further back, a perspective ground plane (road with lane markings,
curb, paved sidewalk, crossings) and objects between camera and facade
(trees, street lamps, signs, parked cars) that move with parallax.  The camera
advances about 1/6 of the view width (at the facade) per frame, so
consecutive frames overlap while places far apart look different.

The query traverse sees the same route at night: much darker with a gamma
curve, bluish ambient light plus orange pools from the street lamps, bright
lamp blobs, some lit windows, sensor noise, and a slightly different camera
(a few pixels of principal-point shift, ~6 % focal-length change).

The query is also driven differently, so that sequence matching has something
to show.  Query frame k (k = 0..199, still 10 Hz) is taken at position p_k
along the route, in reference-step units (p = i is where reference frame i
was taken).  p runs from 0.30 to 198.70, so the query covers the whole
reference route.  Its speed p_{k+1} - p_k varies smoothly between 0.5 and
2.0 reference frames per query frame: seeded Gaussian-smoothed noise
(sigma 9 frames), rescaled to [0, 1] and mapped to log speed, so the profile
spans exactly 0.5..2.0 (a power on the noise is solved for so that the drive
ends at 198.70).  Away from the stop the speed is 0.51..2.00 (mean 1.12).
It goes like this:

  query frames    speed [ref frames / query frame]
  0..20           ~0.85
  20..35          speeds up to 2.0 (top speed at frame 35, p = 39)
  35..50          slows to ~1.1
  50..90          1.05-1.5
  90..114         slows from 1.0 to ~0.75
  115..119        brakes (the 5 advances into the stop, sin^2 ramp)
  120..134        STOP: speed 0 for 15 frames (1.5 s) at p = 137.04 (reference 137)
  134..139        pulls away (5 advances, sin^2 ramp)
  139..165        creeps, 0.51 (the slowest cruising speed) rising to ~1.1
  165..199        1.05-1.37, up to p = 198.70

During the stop, each frame has the same camera pose but new sensor noise, as
a stopped robot sees it.  There is no per-frame position jitter any more: the
speed profile already puts the query cameras between the reference
positions, up to half a step from the nearest one.  The speed noise and the
sensor noise are seeded, so a rerun gives identical files.

Outputs (relative to the repository root)
-----------------------------------------
sample_logs/reference/frame-NNNNN.jpg   reference traverse, 200 JPEGs, 192x144, q85
sample_logs/query/frame-NNNNN.jpg       query traverse, 200 JPEGs (query k at position p_k)
sample_logs/ground_truth.csv            query_index,reference_indices: the reference
                                        frames within +-1 of round(p_k), clipped to 0..199
sample_logs/reference.mcap              same JPEGs as ROS 2 CompressedImage
sample_logs/query.mcap                  (topic /camera/image/compressed), with GNSS
                                        (/gnss, NavSatFix, 5 Hz) and, in the query,
                                        odometry (/odom, Odometry, 20 Hz)
sample_logs/{reference,query}_positions.csv
                                        frame,latitude,longitude of each folder frame

How to rerun
------------
    python3 -m venv /tmp/genvenv
    /tmp/genvenv/bin/pip install numpy pillow mcap mcap-ros2-support pyproj
    /tmp/genvenv/bin/python tools/make_sample_logs.py      # from the repository root

(``--out DIR`` writes elsewhere.)  The run takes about 20 s.  Everything is driven by ``numpy.random.default_rng(SEED)``; rerunning with the
same numpy/Pillow/mcap versions gives byte-identical files (made with numpy 2.4.6,
Pillow 13.0.0, mcap 1.6.0, mcap-ros2-support 0.6.0; other versions may differ in
JPEG or float details, not in content).  After writing,
the script reads the MCAP files back, prints a summary of the query drive
(range of p, cruising speeds, where the stop is) and a cheap distinctiveness
self-check (normalised cross-correlation of 16x12 grey thumbnails, scored
against the ground truth above).
"""

import argparse
import calendar
import io
import os
import shutil
import sys

import numpy as np
from PIL import Image

SEED = 20250601

# Output image and camera (final-resolution pixel units).
W, H = 192, 144
SS = 2  # supersampling factor used while rendering
F = 0.866 * W  # focal length in px (60 deg horizontal field of view)
CX, CY = W / 2.0, 0.595 * H  # principal point; CY is the horizon row
HC = 1.6  # camera height above the ground [m]
JPEG_QUALITY = 85

# Scene geometry [m]: the camera moves along +x, looking at the facades.
D_FACADE = 20.0  # distance from the camera line to the facade plane
D_SKYLINE = 70.0  # distance to the hazy background skyline
D_TREE, D_SIGN, D_LAMP, D_CAR = 15.6, 13.8, 13.5, 11.8
SIDE_WALL_LEN = 25.0  # how far side-street walls extend behind the facade
TEX_RES = 20  # facade texture resolution [px/m]
GROUND_RES = 10  # ground noise texture resolution [px/m]
ZMAX = 16.0  # facade texture height [m]

N_FRAMES = 200
VIEW_WIDTH = W / F * D_FACADE  # width of the view at the facade [m]
STEP = VIEW_WIDTH / 6.0  # camera advance per frame [m]
X_START = 30.0
X_END = X_START + (N_FRAMES - 1) * STEP
WORLD_LEN = X_END + 60.0  # world x range is [0, WORLD_LEN)
FPS = 10
REF_START = "2025-06-01T12:00:00Z"
QUERY_START = "2025-12-01T22:00:00Z"

# Query drive: N_QUERY frames at positions p_k along the route, in reference-step units
# (p = i is reference frame i's camera).  The speed p_{k+1} - p_k varies smoothly between
# SPEED_MIN and SPEED_MAX (Gaussian-smoothed seeded noise, time scale SPEED_SMOOTH frames);
# query frames STOP_FIRST .. STOP_FIRST + STOP_FRAMES - 1 stand still at one place, with
# STOP_RAMP frames of braking before and of pulling away after.  The profile is scaled so
# that the drive runs from P_START to P_END.
N_QUERY = 200
SPEED_MIN, SPEED_MAX = 0.5, 2.0  # reference frames per query frame, while cruising
SPEED_SMOOTH = 9.0  # sigma of the Gaussian smoothing of the speed noise [frames]
STOP_FIRST, STOP_FRAMES, STOP_RAMP = 120, 15, 5
P_START, P_END = 0.3, 198.7

# Query (night) camera changes.
QUERY_SCALE = 1.06  # focal-length ratio query / reference
QUERY_SHIFT = (4.0, -3.0)  # principal-point shift (du, dv) in px
GT_RADIUS = 1  # reference frames within this many frames count as matches

TOPIC = "/camera/image/compressed"
SCHEMA_NAME = "sensor_msgs/msg/CompressedImage"
SEP = "=" * 80

# Positions.  The route is a gentle curve in the east-north plane (heading
# ROUTE_HEADING0 + ROUTE_SWING * sin(2 pi s / ROUTE_WAVE) at arc length s); p = i is
# STEP * i metres along it.  Both logs carry GNSS (sensor_msgs/NavSatFix at GNSS_HZ, not
# at frame times, GNSS_SIGMA metres of white noise per axis); the query log also carries
# wheel odometry (nav_msgs/Odometry at ODOM_HZ) that over-reads distance by ODOM_SCALE and
# whose heading drifts by ODOM_DRIFT radians a second.
ORIGIN = (59.91387, 10.75225, 30.0)  # latitude, longitude [deg], altitude [m] of s = 0
ROUTE_HEADING0, ROUTE_SWING, ROUTE_WAVE = 0.35, 0.6, 420.0
GNSS_TOPIC, ODOM_TOPIC = "/gnss", "/odom"
GNSS_HZ, GNSS_OFFSET_S, GNSS_SIGMA = 5, 0.037, 0.7
ODOM_HZ, ODOM_SCALE, ODOM_DRIFT = 20, 1.03, 0.004
NAVSATFIX_MSGDEF = """# Navigation Satellite fix for any Global Navigation Satellite System

uint8 COVARIANCE_TYPE_UNKNOWN = 0
uint8 COVARIANCE_TYPE_APPROXIMATED = 1
uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
uint8 COVARIANCE_TYPE_KNOWN = 3

std_msgs/Header header
NavSatStatus status
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 position_covariance_type

================================================================================
MSG: sensor_msgs/NavSatStatus
int8 STATUS_NO_FIX =  -1
int8 STATUS_FIX =      0
int8 STATUS_SBAS_FIX = 1
int8 STATUS_GBAS_FIX = 2
int8 status
uint16 SERVICE_GPS =     1
uint16 SERVICE_GLONASS = 2
uint16 SERVICE_COMPASS = 4
uint16 SERVICE_GALILEO = 8
uint16 service

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
ODOMETRY_MSGDEF = """# This represents an estimate of a position and velocity in free space.

std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec

================================================================================
MSG: geometry_msgs/PoseWithCovariance
Pose pose
float64[36] covariance

================================================================================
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
float64 x 0
float64 y 0
float64 z 0
float64 w 1

================================================================================
MSG: geometry_msgs/TwistWithCovariance
Twist twist
float64[36] covariance

================================================================================
MSG: geometry_msgs/Twist
Vector3  linear
Vector3  angular

================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""
COMPRESSED_IMAGE_MSGDEF = f"""# This message contains a compressed image.

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera
                             # origin of frame should be optical center of cameara
                             # +x should point to the right in the image
                             # +y should point down in the image
                             # +z should point into to plane of the image

string format                # Specifies the format of the data
                             #   Acceptable values differ by the image transport used:
                             #   - compressed_image_transport:
                             #       ORIG_PIXFMT; CODEC compressed [COMPRESSED_PIXFMT]
                             #     where:
                             #     - ORIG_PIXFMT is pixel format of the raw image, i.e.
                             #       the content of sensor_msgs/Image/encoding with
                             #       values from include/sensor_msgs/image_encodings.h
                             #     - CODEC is one of [jpeg, png]
                             #     - COMPRESSED_PIXFMT is only appended for color images
                             #       and is the pixel format used by the compression
                             #       algorithm. Valid values for jpeg encoding are:
                             #       [bgr8, rgb8]. Valid values for png encoding are:
                             #       [bgr8, rgb8, rgba8, bgra8].
                             #   - foxglove_bridge:
                             #       the format may be set to one of [jpeg, png].

uint8[] data                 # Compressed image buffer

{SEP}
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id

{SEP}
MSG: builtin_interfaces/Time
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"""


# ---------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------


def value_noise(rng, h, w, cell):
    """Smooth value noise in [0, 1] of shape (h, w) with feature size `cell` px."""
    gh, gw = h // cell + 2, w // cell + 2
    grid = rng.random((gh, gw), dtype=np.float32)
    ys = np.arange(h, dtype=np.float32) / cell
    xs = np.arange(w, dtype=np.float32) / cell
    y0 = ys.astype(np.int64)
    x0 = xs.astype(np.int64)
    fy = ys - y0
    fx = xs - x0
    fy = (fy * fy * (3 - 2 * fy))[:, None]
    fx = (fx * fx * (3 - 2 * fx))[None, :]
    g00 = grid[y0][:, x0]
    g01 = grid[y0][:, x0 + 1]
    g10 = grid[y0 + 1][:, x0]
    g11 = grid[y0 + 1][:, x0 + 1]
    top = g00 * (1 - fx) + g01 * fx
    bot = g10 * (1 - fx) + g11 * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def fbm(rng, h, w, cells, weights):
    out = np.zeros((h, w), np.float32)
    for c, wt in zip(cells, weights):
        out += wt * value_noise(rng, h, w, c)
    return out / float(sum(weights))


def bilinear(tex, r, c):
    """Sample tex (H, W[, C]) at float row/col arrays, clamped to the border."""
    th, tw = tex.shape[:2]
    r = np.clip(r, 0.0, th - 1.001)
    c = np.clip(c, 0.0, tw - 1.001)
    r0 = r.astype(np.int64)
    c0 = c.astype(np.int64)
    fr = (r - r0).astype(np.float32)
    fc = (c - c0).astype(np.float32)
    if tex.ndim == 3:
        fr = fr[:, None]
        fc = fc[:, None]
    return (tex[r0, c0] * (1 - fr) * (1 - fc) + tex[r0, c0 + 1] * (1 - fr) * fc
            + tex[r0 + 1, c0] * fr * (1 - fc) + tex[r0 + 1, c0 + 1] * fr * fc)


def hash01(a, b, salt=0):
    """Deterministic per-cell pseudo-random value in [0, 1) for integer arrays."""
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    h = (a * 73856093) ^ (b * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return ((h & 0xFFFF).astype(np.float32)) / 65536.0


def jitter_colour(rng, base, amount=0.06):
    c = np.asarray(base, np.float32) * rng.uniform(0.88, 1.1)
    c = c + rng.uniform(-amount, amount, 3)
    return np.clip(c, 0.02, 0.98).astype(np.float32)


FACADE_PALETTE = [
    (0.58, 0.27, 0.19),  # brick
    (0.70, 0.36, 0.24),  # light brick
    (0.80, 0.70, 0.52),  # sandstone
    (0.90, 0.88, 0.82),  # cream
    (0.62, 0.62, 0.62),  # concrete
    (0.55, 0.67, 0.80),  # pastel blue
    (0.60, 0.75, 0.58),  # pastel green
    (0.92, 0.80, 0.42),  # ochre
    (0.88, 0.60, 0.62),  # pink
    (0.86, 0.55, 0.30),  # orange
    (0.32, 0.32, 0.36),  # dark grey
    (0.45, 0.52, 0.40),  # olive
]
SATURATED = [
    (0.80, 0.12, 0.10), (0.10, 0.45, 0.20), (0.12, 0.25, 0.65),
    (0.90, 0.75, 0.10), (0.08, 0.08, 0.08), (0.55, 0.15, 0.50),
    (0.95, 0.45, 0.05), (0.05, 0.55, 0.60),
]
CAR_COLOURS = [
    (0.75, 0.08, 0.06), (0.10, 0.20, 0.55), (0.90, 0.90, 0.88),
    (0.62, 0.64, 0.66), (0.07, 0.07, 0.08), (0.12, 0.40, 0.18),
    (0.90, 0.75, 0.10), (0.45, 0.30, 0.20),
]


# ---------------------------------------------------------------------------
# World generation
# ---------------------------------------------------------------------------


class World:
    pass


def px(v):
    return int(round(v * TEX_RES))


def build_world(rng):
    wd = World()
    ncol = px(WORLD_LEN) + 2
    nrow = px(ZMAX) + 2
    tex = np.zeros((nrow, ncol, 3), np.float32)  # row index = height * TEX_RES
    emis = np.zeros((nrow, ncol), np.float32)  # night-time emission (lit windows)
    heights = np.zeros(ncol, np.float32)  # building top per column [m]; 0 = gap
    buildings = []
    gaps = []

    def rect(x0, x1, z0, z1, colour, e=None):
        c0, c1 = max(px(x0), 0), min(px(x1), ncol)
        r0, r1 = max(px(z0), 0), min(px(z1), nrow)
        if c1 > c0 and r1 > r0:
            tex[r0:r1, c0:c1] = colour
            if e is not None:
                emis[r0:r1, c0:c1] = e

    def window(x0, x1, z0, z1, frame_col, frame_t, lit_p):
        # Frame, glass with a vertical reflection gradient, mullions, curtains.
        rect(x0, x1, z0, z1, frame_col)
        gx0, gx1, gz0, gz1 = x0 + frame_t, x1 - frame_t, z0 + frame_t, z1 - frame_t
        c0, c1, r0, r1 = px(gx0), px(gx1), px(gz0), px(gz1)
        if c1 <= c0 or r1 <= r0:
            return
        glass = np.array([0.14, 0.19, 0.25], np.float32) * rng.uniform(0.6, 1.6)
        grad = np.linspace(0.8, 1.5, r1 - r0, dtype=np.float32)[:, None, None]
        tex[r0:r1, c0:c1] = np.clip(glass * grad, 0, 1)
        if rng.random() < 0.3:  # curtain in the upper part
            cz = gz0 + (gz1 - gz0) * rng.uniform(0.35, 0.7)
            rect(gx0, gx1, cz, gz1, jitter_colour(rng, (0.85, 0.80, 0.68), 0.08))
        if gx1 - gx0 > 0.9 and rng.random() < 0.7:
            xm = 0.5 * (gx0 + gx1)
            rect(xm - frame_t / 2, xm + frame_t / 2, gz0, gz1, frame_col)
        if rng.random() < 0.5:
            zm = gz0 + 0.68 * (gz1 - gz0)
            rect(gx0, gx1, zm - frame_t / 2, zm + frame_t / 2, frame_col)
        if rng.random() < lit_p:
            emis[r0:r1, c0:c1] = rng.uniform(0.45, 1.0)

    x = 2.0
    since_street = 0.0
    next_street = rng.uniform(70, 140)
    while x < WORLD_LEN:
        if since_street > next_street and x > X_START - 5 and x < WORLD_LEN - 30:
            gw = rng.uniform(10.0, 14.0)
            gaps.append((x, x + gw))
            x += gw
            since_street = 0.0
            next_street = rng.uniform(90, 170)
            continue
        bw = rng.uniform(6.0, 22.0)
        x0, x1 = x, min(x + bw, WORLD_LEN)
        hb = rng.uniform(4.5, 13.5)
        base = jitter_colour(rng, FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))])
        rect(x0, x1, 0, ZMAX, base)
        heights[px(x0):px(x1)] = hb
        b = {"x0": x0, "x1": x1, "h": hb, "colour": base}
        buildings.append(b)

        # Brick coursing for brick-like colours.
        if base[0] > base[2] + 0.2 and rng.random() < 0.6:
            for z in np.arange(0.25, hb, 0.25):
                rect(x0, x1, z, z + 0.04, base * 0.82)

        # Ground floor.
        gf = rng.uniform(3.2, 4.4)
        trim = np.clip(base * rng.uniform(0.55, 0.8), 0, 1)
        if rng.random() < 0.55:  # shopfront
            sign_col = np.array(SATURATED[rng.integers(len(SATURATED))], np.float32)
            sx = x0 + rng.uniform(0.4, 1.2)
            while sx < x1 - 2.5:
                sw = min(rng.uniform(2.0, 4.5), x1 - 0.5 - sx)
                if sw < 1.5:
                    break
                lit = rng.uniform(0.3, 0.7) if rng.random() < 0.4 else None
                rect(sx, sx + sw, 0.3, gf - 1.1, trim)
                rect(sx + 0.1, sx + sw - 0.1, 0.4, gf - 1.2,
                     np.array([0.2, 0.24, 0.28], np.float32) * rng.uniform(0.7, 1.5), lit)
                if rng.random() < 0.5:  # goods / display blocks in the window
                    for _ in range(rng.integers(1, 4)):
                        dx = sx + rng.uniform(0.2, max(0.3, sw - 0.9))
                        rect(dx, dx + rng.uniform(0.3, 0.7), 0.45, 0.45 + rng.uniform(0.3, 1.0),
                             jitter_colour(rng, SATURATED[rng.integers(len(SATURATED))], 0.1))
                sx += sw + rng.uniform(0.6, 1.5)
                if sx < x1 - 1.4 and rng.random() < 0.6:  # shop door
                    rect(sx, sx + 1.0, 0.0, 2.3, trim)
                    rect(sx + 0.08, sx + 0.92, 0.0, 2.22, (0.12, 0.14, 0.16))
                    sx += 1.0 + rng.uniform(0.4, 1.0)
            # Sign board with "lettering" along the top of the ground floor.
            bx0 = x0 + rng.uniform(0.3, 1.5)
            bx1 = min(bx0 + rng.uniform(3.0, 9.0), x1 - 0.3)
            if bx1 > bx0 + 1.5:
                rect(bx0, bx1, gf - 0.95, gf - 0.2, sign_col)
                letter = np.clip(1.2 - sign_col, 0.05, 1.0)
                lx = bx0 + 0.2
                while lx < bx1 - 0.4:
                    lw = rng.uniform(0.15, 0.35)
                    rect(lx, lx + lw, gf - 0.8, gf - 0.8 + rng.uniform(0.25, 0.45), letter,
                         0.6 if rng.random() < 0.5 else None)
                    lx += lw + rng.uniform(0.06, 0.25)
            if rng.random() < 0.4:  # striped awning
                ac = np.array(SATURATED[rng.integers(len(SATURATED))], np.float32)
                ax0, ax1 = x0 + 0.2, x1 - 0.2
                az = gf - 1.1
                sw = rng.uniform(0.3, 0.6)
                k = 0
                for ax in np.arange(ax0, ax1, sw):
                    rect(ax, min(ax + sw, ax1), az - 0.6, az,
                         ac if k % 2 == 0 else (0.92, 0.9, 0.85))
                    k += 1
        else:  # residential ground floor: doors and small windows
            n_doors = int(rng.integers(1, 3))
            door_col = jitter_colour(rng, SATURATED[rng.integers(len(SATURATED))], 0.1) * 0.7
            slots = np.sort(rng.uniform(x0 + 0.8, max(x0 + 1.0, x1 - 2.2), n_doors))
            for dx in slots:
                dwid = rng.uniform(1.0, 1.6)
                dh = rng.uniform(2.2, 2.7)
                rect(dx - 0.12, dx + dwid + 0.12, 0.0, dh + 0.12, trim)
                rect(dx, dx + dwid, 0.0, dh, door_col)
                if rng.random() < 0.5:
                    rect(dx + 0.15, dx + dwid - 0.15, dh - 0.55, dh - 0.15, (0.2, 0.24, 0.3))
                rect(dx - 0.3, dx + dwid + 0.3, 0.0, 0.18, (0.55, 0.55, 0.52))
            wx = x0 + rng.uniform(0.5, 1.0)
            while wx < x1 - 1.2:
                if np.all(np.abs(slots + 0.7 - (wx + 0.45)) > 1.6):
                    window(wx, wx + 0.9, 1.0, 2.4, trim, 0.08, 0.15)
                wx += rng.uniform(1.6, 2.6)
        if rng.random() < 0.25:  # posters / graffiti
            for _ in range(rng.integers(1, 4)):
                gx = rng.uniform(x0, max(x0 + 0.1, x1 - 1.0))
                gz = rng.uniform(0.2, 1.4)
                rect(gx, gx + rng.uniform(0.5, 1.5), gz, gz + rng.uniform(0.4, 1.0),
                     jitter_colour(rng, SATURATED[rng.integers(len(SATURATED))], 0.15))
        rect(x0, x1, gf - 0.12, gf + 0.1, trim)  # string course above ground floor

        # Upper floors: a window grid with per-building size and spacing.
        fh = rng.uniform(2.7, 3.8)
        ww = rng.uniform(0.6, 1.9)
        wh = rng.uniform(1.0, min(2.1, fh - 0.7))
        sxp = ww + rng.uniform(0.5, 2.6)
        frame_col = (np.array((0.92, 0.92, 0.9), np.float32) if rng.random() < 0.5
                     else np.clip(base * rng.uniform(0.4, 0.7), 0, 1))
        frame_t = rng.uniform(0.06, 0.14)
        margin = rng.uniform(0.4, 1.4)
        ncols = int((x1 - x0 - 2 * margin + (sxp - ww)) // sxp)
        off = x0 + 0.5 * ((x1 - x0) - (ncols * sxp - (sxp - ww)))
        sill = rng.uniform(0.6, 1.0)
        balconies = rng.random() < 0.3
        shutters = rng.random() < 0.2
        shutter_col = jitter_colour(rng, SATURATED[rng.integers(len(SATURATED))], 0.1) * 0.8
        lit_p = rng.uniform(0.02, 0.15)
        cornice = rng.uniform(0.25, 0.6)
        z = gf + 0.1
        while z + sill + wh < hb - cornice - 0.2:
            for ci in range(max(ncols, 0)):
                wx0 = off + ci * sxp
                window(wx0, wx0 + ww, z + sill, z + sill + wh, frame_col, frame_t, lit_p)
                if shutters:
                    sw = ww * 0.45
                    rect(wx0 - sw, wx0, z + sill, z + sill + wh, shutter_col)
                    rect(wx0 + ww, wx0 + ww + sw, z + sill, z + sill + wh, shutter_col)
                if balconies and rng.random() < 0.5:
                    bx0, bx1 = wx0 - 0.25, wx0 + ww + 0.25
                    rect(bx0, bx1, z + 0.05, z + 0.2, trim * 0.8)
                    rect(bx0, bx1, z + 1.0, z + 1.08, (0.1, 0.1, 0.1))
                    for rx in np.arange(bx0, bx1, 0.14):
                        rect(rx, rx + 0.04, z + 0.2, z + 1.0, (0.1, 0.1, 0.1))
            if rng.random() < 0.35:
                rect(x0, x1, z - 0.06, z + 0.04, trim)
            z += fh
        rect(x0, x1, hb - cornice, hb, np.clip(base * rng.uniform(0.55, 1.25), 0, 1))
        if rng.random() < 0.5:  # drainpipe
            dx = x0 + 0.15 if rng.random() < 0.5 else x1 - 0.3
            rect(dx, dx + 0.1, 0.0, hb, (0.22, 0.22, 0.22))
        if rng.random() < 0.35:  # pitched roof: raises the skyline profile
            rise = rng.uniform(1.2, min(3.0, ZMAX - hb - 0.2))
            roof_col = (np.array((0.45, 0.20, 0.15), np.float32) if rng.random() < 0.6
                        else np.array((0.24, 0.26, 0.30), np.float32))
            roof_col = jitter_colour(rng, roof_col, 0.04)
            cols = np.arange(px(x0), min(px(x1), ncol))
            xs = cols / TEX_RES
            xc, half = 0.5 * (x0 + x1), 0.5 * (x1 - x0)
            top = hb + rise * np.clip(1 - np.abs(xs - xc) / half, 0, 1)
            heights[cols] = top
            r0 = px(hb)
            for i, cc in enumerate(cols):
                r1 = int(top[i] * TEX_RES)
                tex[r0:r1, cc] = roof_col
                tex[r0:r1:8, cc] = roof_col * 0.7  # tile rows
            if rng.random() < 0.6:  # chimney
                chx = rng.uniform(x0 + 1, max(x0 + 1.5, x1 - 1.5))
                chh = hb + rise * np.clip(1 - abs(chx - xc) / half, 0, 1) + 0.8
                rect(chx, chx + 0.6, hb, min(chh, ZMAX - 0.1), (0.42, 0.25, 0.2))
                heights[px(chx):px(chx + 0.6)] = np.maximum(
                    heights[px(chx):px(chx + 0.6)], min(chh, ZMAX - 0.1))
        x = x1 + (rng.uniform(0.0, 0.6) if rng.random() < 0.3 else 0.0)
        since_street += bw

    # Grain and weathering over the whole facade strip.
    grain = fbm(rng, nrow, ncol, [3, 11, 60], [0.15, 0.3, 0.6])
    tex *= (0.86 + 0.28 * grain)[:, :, None]
    np.clip(tex, 0, 1, out=tex)
    wd.tex, wd.emis, wd.heights = tex, emis, heights
    wd.buildings, wd.gaps = buildings, gaps
    wd.ncol = ncol

    # Building adjacent to each side of each gap (for side-street walls).
    wd.gap_walls = []
    for g0, g1 in gaps:
        left = max((b for b in buildings if b["x1"] <= g0 + 1e-6), key=lambda b: b["x1"])
        right = min((b for b in buildings if b["x0"] >= g1 - 1e-6), key=lambda b: b["x0"])
        wd.gap_walls.append((g0, g1, left, right))

    # Background skyline at D_SKYLINE: hazy blocks.
    sky_off = 80.0
    sky_len = WORLD_LEN + 2 * sky_off
    sres = 4
    n_sky = int(sky_len * sres) + 2
    sky_h = np.zeros(n_sky, np.float32)
    sky_c = np.zeros((n_sky, 3), np.float32)
    sx = 0.0
    while sx < sky_len:
        w_ = rng.uniform(4.0, 18.0)
        h_ = rng.uniform(8.0, 32.0) if rng.random() < 0.85 else 0.0
        c_ = np.clip(np.array([0.60, 0.66, 0.76]) + rng.uniform(-0.07, 0.07, 3), 0, 1)
        i0, i1 = int(sx * sres), min(int((sx + w_) * sres), n_sky)
        sky_h[i0:i1] = h_
        sky_c[i0:i1] = c_
        sx += w_
    wd.sky_off, wd.sky_res, wd.sky_h, wd.sky_c = sky_off, sres, sky_h, sky_c

    # Clouds (far away, move slowly) and ground noise.
    wd.cloud_dist = 400.0
    wd.cloud_res = 1.0
    wd.cloud_off = 700.0
    wd.clouds = fbm(rng, 300, int(WORLD_LEN + 2 * wd.cloud_off), [40, 14, 5], [0.6, 0.3, 0.1])
    wd.ground_noise = fbm(rng, int(40 * GROUND_RES), int(WORLD_LEN * GROUND_RES) + 2,
                          [2, 7, 30], [0.15, 0.3, 0.4])

    # Road surface features.
    wd.patches = []
    for _ in range(int(WORLD_LEN / 25)):
        p0, d0 = rng.uniform(0, WORLD_LEN), rng.uniform(3.5, 11.0)
        wd.patches.append((p0, p0 + rng.uniform(1.5, 6.0), d0, d0 + rng.uniform(0.6, 2.0),
                           rng.uniform(0.7, 1.25)))
    wd.manholes = [(rng.uniform(0, WORLD_LEN), rng.uniform(5.0, 11.0))
                   for _ in range(int(WORLD_LEN / 45))]

    # Objects between camera and facade.
    def in_gap(xx, pad=0.0):
        return any(g0 - pad <= xx <= g1 + pad for g0, g1 in gaps)

    sprites = []
    xx = rng.uniform(2, 10)
    while xx < WORLD_LEN:
        if not in_gap(xx, 2.0):
            sprites.append({"kind": "tree", "x": xx, "d": D_TREE + rng.uniform(-0.6, 0.6),
                            "trunk": rng.uniform(1.8, 2.9), "rx": rng.uniform(1.1, 2.4),
                            "rz": rng.uniform(1.4, 2.8), "noff": rng.uniform(0, 400),
                            "colour": np.array([rng.uniform(0.15, 0.35), rng.uniform(0.35, 0.55),
                                                rng.uniform(0.10, 0.25)], np.float32)})
        xx += rng.uniform(6.0, 34.0)
    xx = rng.uniform(5, 20)
    while xx < WORLD_LEN:
        if not in_gap(xx, 1.0):
            sprites.append({"kind": "lamp", "x": xx, "d": D_LAMP, "h": rng.uniform(5.2, 6.0)})
        xx += rng.uniform(20.0, 34.0)
    xx = rng.uniform(5, 30)
    while xx < WORLD_LEN:
        if not in_gap(xx, 1.0):
            sprites.append({"kind": "sign", "x": xx, "d": D_SIGN,
                            "shape": int(rng.integers(4)), "h": rng.uniform(2.0, 2.6),
                            "colour": np.array(SATURATED[rng.integers(3)], np.float32)})
        xx += rng.uniform(15.0, 60.0)
    xx = rng.uniform(3, 15)
    while xx < WORLD_LEN:
        if not in_gap(xx, 4.0):
            ln = rng.uniform(3.8, 4.9)
            sprites.append({"kind": "car", "x": xx, "d": D_CAR + rng.uniform(-0.3, 0.3),
                            "len": ln, "roof": rng.uniform(1.35, 1.6),
                            "colour": jitter_colour(rng, CAR_COLOURS[rng.integers(len(CAR_COLOURS))],
                                                    0.04)})
            xx += ln + rng.uniform(0.8, 2.0)
            if rng.random() < 0.45:
                xx += rng.uniform(8.0, 45.0)
        else:
            xx += 3.0
    sprites.sort(key=lambda s: -s["d"])  # paint far to near
    wd.sprites = sprites
    wd.lamp_pos = [(s["x"] - 0.4, s["d"], s["h"] - 0.3)
                   for s in sprites if s["kind"] == "lamp"]  # lamp heads (light sources)
    wd.tree_noise = fbm(rng, 256, 1024, [4, 12], [0.5, 0.5])
    return wd


# ---------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------


def ground_albedo(wd, xw, d):
    """Albedo of the ground plane at world x `xw`, distance `d` from the camera line."""
    n = bilinear(wd.ground_noise, np.clip(d, 0, 39.8) * GROUND_RES, xw * GROUND_RES)
    col = np.empty(xw.shape + (3,), np.float32)
    asphalt = (0.26 + 0.16 * n)[:, None] * np.array([1.0, 1.0, 1.03], np.float32)
    col[:] = asphalt
    for x0, x1, d0, d1, k in wd.patches:
        m = (xw >= x0) & (xw < x1) & (d >= d0) & (d < d1)
        if m.any():
            col[m] *= k
    for mx, md in wd.manholes:
        r2 = (xw - mx) ** 2 + (d - md) ** 2
        col[r2 < 0.35 ** 2] *= 0.55
        col[(r2 < 0.3 ** 2) & (r2 > 0.24 ** 2)] = 0.45
    paint = np.array([0.88, 0.88, 0.84], np.float32) * (0.75 + 0.25 * n)[:, None]
    lane = (np.abs(d - 7.0) < 0.09) & (np.mod(xw, 9.0) < 3.0)
    col[lane] = paint[lane]
    edge = np.abs(d - 10.6) < 0.06
    col[edge] = paint[edge] * 0.95
    gi = np.clip((xw * TEX_RES).astype(np.int64), 0, wd.ncol - 1)
    gap = wd.heights[gi] <= 0
    gutter = (d >= 12.75) & (d < 13.0) & ~gap
    col[gutter] *= 0.7
    curb = (d >= 13.0) & (d < 13.25) & ~gap
    col[curb] = np.array([0.72, 0.71, 0.68], np.float32) * (0.9 + 0.15 * n)[curb, None]
    walk = (d >= 13.25) & ~gap
    if walk.any():
        tx = np.floor(xw[walk] / 1.2).astype(np.int64)
        td = np.floor((d[walk] - 13.25) / 1.2).astype(np.int64)
        fx = np.mod(xw[walk], 1.2)
        fd = np.mod(d[walk] - 13.25, 1.2)
        t = hash01(tx, td, 7)
        tile = np.array([0.62, 0.60, 0.56], np.float32) * (0.85 + 0.25 * t)[:, None]
        tile *= (0.9 + 0.15 * n[walk])[:, None]
        joint = (fx < 0.05) | (fd < 0.05)
        tile[joint] *= 0.6
        tile[d[walk] > D_FACADE - 0.35] *= 0.7
        col[walk] = tile
    # Side-street crossings: zebra crossing and a centre line into the distance.
    for g0, g1, _, _ in wd.gap_walls:
        m = gap & (xw >= g0) & (xw < g1)
        if not m.any():
            continue
        zebra = m & (d > 13.6) & (d < 17.0) & (np.mod(xw - g0, 1.0) < 0.5)
        col[zebra] = paint[zebra]
        centre = m & (d > 18.0) & (np.abs(xw - 0.5 * (g0 + g1)) < 0.08) & (np.mod(d, 6.0) < 3.0)
        col[centre] = paint[centre]
    return col


def facade_albedo(wd, xw, z):
    r = z * TEX_RES
    c = xw * TEX_RES
    return bilinear(wd.tex, r, c), bilinear(wd.emis, r, c)


def render_sprite(s, u, v, cam_x, f, cx, cy, tree_noise):
    """Evaluate one sprite on pixel coordinates (u, v); returns (mask, colour)."""
    sc = f / s["d"]
    X = (u - cx) / sc + cam_x - s["x"]
    Z = HC - (v - cy) / sc
    n = X.shape
    col = np.zeros(n + (3,), np.float32)
    mask = np.zeros(n, bool)
    k = s["kind"]
    if k == "tree":
        trunk = (np.abs(X) < 0.14 + 0.04 * (Z < 0.4)) & (Z >= 0) & (Z < s["trunk"] + 0.5)
        col[trunk] = (0.30, 0.22, 0.15)
        mask |= trunk
        zc = s["trunk"] + s["rz"] * 0.85
        nz = bilinear(tree_noise, np.clip((Z - zc + 4) * 30, 0, 255),
                      np.mod((X + 4) * 30 + s["noff"], 1000))
        r = (X / s["rx"]) ** 2 + ((Z - zc) / s["rz"]) ** 2
        can = r < 1.0 - 0.45 * (nz - 0.3)
        shade = (0.55 + 0.8 * nz) * (1.0 + 0.25 * np.clip((Z - zc) / s["rz"], -1, 1))
        col[can] = s["colour"] * shade[can, None]
        mask |= can
    elif k == "lamp":
        h = s["h"]
        pole = (np.abs(X) < 0.07 + 0.04 * (Z < 1.0)) & (Z >= 0) & (Z < h)
        arm = (X > -0.6) & (X < 0.05) & (Z > h - 0.12) & (Z < h)
        head = (X > -0.75) & (X < -0.05) & (Z > h - 0.32) & (Z < h - 0.08)
        m = pole | arm | head
        col[m] = (0.18, 0.21, 0.19)
        lens = (X > -0.7) & (X < -0.1) & (Z > h - 0.32) & (Z < h - 0.24)
        col[lens] = (0.85, 0.85, 0.78)
        mask |= m
    elif k == "sign":
        h = s["h"]
        pole = (np.abs(X) < 0.045) & (Z >= 0) & (Z < h + 0.3)
        col[pole] = (0.55, 0.56, 0.58)
        mask |= pole
        zc = h + 0.3
        shp = s["shape"]
        if shp == 0:  # round: coloured ring, white centre
            r = np.sqrt(X ** 2 + (Z - zc) ** 2)
            plate = r < 0.33
            col[plate] = s["colour"]
            col[plate & (r < 0.24)] = (0.93, 0.93, 0.93)
            bar = plate & (r < 0.24) & (np.abs(Z - zc) < 0.05)
            col[bar] = (0.1, 0.1, 0.1)
        elif shp == 1:  # square blue with white symbol
            plate = (np.abs(X) < 0.3) & (np.abs(Z - zc) < 0.3)
            col[plate] = (0.1, 0.25, 0.7)
            sym = plate & (np.abs(X) < 0.08) & (np.abs(Z - zc) < 0.2)
            col[sym] = (0.95, 0.95, 0.95)
        elif shp == 2:  # yellow diamond
            plate = (np.abs(X) + np.abs(Z - zc)) < 0.38
            col[plate] = (0.1, 0.1, 0.1)
            col[plate & ((np.abs(X) + np.abs(Z - zc)) < 0.32)] = (0.95, 0.8, 0.1)
        else:  # street-name plate
            plate = (X > -0.7) & (X < 0.7) & (np.abs(Z - zc) < 0.17)
            col[plate] = (0.1, 0.4, 0.25)
            txt = plate & (np.abs(Z - zc) < 0.07) & (np.mod(X * 9, 1.0) < 0.6) & (np.abs(X) < 0.6)
            col[txt] = (0.95, 0.95, 0.95)
        mask |= plate
    elif k == "car":
        L = s["len"]
        hl = L / 2
        body = (np.abs(X) < hl) & (Z > 0.28) & (Z < 1.0)
        body &= ~((np.abs(X) > hl - 0.25) & (Z > 0.85))  # rounded corners
        roof = s["roof"]
        t = np.clip((Z - 1.0) / (roof - 1.0), 0, 1)
        cab_half = hl * (0.78 - 0.25 * t)
        cab = (Z >= 1.0) & (Z < roof) & (np.abs(X + 0.15) < cab_half)
        col[body | cab] = s["colour"]
        win = cab & (Z > 1.04) & (Z < roof - 0.07) & (np.abs(X + 0.15) < cab_half - 0.08)
        win &= np.abs(X + 0.15) > 0.05
        col[win] = (0.12, 0.15, 0.2)
        col[body & (Z < 0.45)] *= 0.45  # sill / bumper shadow
        lights = body & (np.abs(X) > hl - 0.15) & (Z > 0.7) & (Z < 0.85)
        col[lights] = (0.9, 0.3, 0.2)
        mask |= body | cab
        for wx in (-hl + 0.8, hl - 0.8):
            r = np.sqrt((X - wx) ** 2 + (Z - 0.32) ** 2)
            wheel = r < 0.32
            col[wheel] = (0.06, 0.06, 0.06)
            col[wheel & (r < 0.15)] = (0.55, 0.55, 0.55)
            mask |= wheel
    return mask, col


SPRITE_EXTENT = {"tree": (-3.0, 3.0, 0.0, 9.5), "lamp": (-0.8, 0.2, 0.0, 6.1),
                 "sign": (-0.75, 0.75, 0.0, 3.3), "car": (-2.6, 2.6, 0.0, 1.7)}


def render_scene(wd, cam_x, f, cx, cy):
    """Render albedo, emission, world points and a sky mask at SS x resolution.

    f, cx, cy are given in final-resolution pixels.
    """
    hs, ws = H * SS, W * SS
    f, cx, cy = f * SS, cx * SS, cy * SS
    u = (np.arange(ws, dtype=np.float64) + 0.5)[None, :].repeat(hs, 0)
    v = (np.arange(hs, dtype=np.float64) + 0.5)[:, None].repeat(ws, 1)
    alb = np.zeros((hs, ws, 3), np.float32)
    emis = np.zeros((hs, ws), np.float32)
    P = np.zeros((hs, ws, 3), np.float64)  # world point: x, depth, height
    sky = np.zeros((hs, ws), bool)

    xf = cam_x + (u - cx) * D_FACADE / f
    zf = HC + (cy - v) * D_FACADE / f
    hcol = wd.heights[np.clip((xf * TEX_RES).astype(np.int64), 0, wd.ncol - 1)]
    below = zf < 0  # ground nearer than the facade
    bld = (zf >= 0) & (zf < hcol)
    rest = ~below & ~bld

    # Facade.
    a, e = facade_albedo(wd, xf[bld], zf[bld])
    alb[bld], emis[bld] = a, e
    P[bld] = np.stack([xf[bld], np.full(bld.sum(), D_FACADE), zf[bld]], -1)

    # Near ground.
    d = f * HC / np.maximum(v[below] - cy, 1e-6)
    xg = cam_x + (u[below] - cx) * d / f
    alb[below] = ground_albedo(wd, xg, d)
    P[below] = np.stack([xg, d, np.zeros_like(d)], -1)

    # Through side-street gaps: side walls, then far road, then skyline/sky.
    in_gap = rest & (hcol <= 0)
    todo = rest.copy()
    for g0, g1, left, right in wd.gap_walls:
        m = in_gap & (xf >= g0) & (xf < g1)
        if not m.any():
            continue
        um, vm = u[m], v[m]
        dg = np.where(vm > cy, f * HC / np.maximum(vm - cy, 1e-6), np.inf)
        xwall = np.where(um > cx, g1, g0)
        dw = np.where(np.abs(um - cx) > 1e-6, f * (xwall - cam_x) / np.where(
            np.abs(um - cx) > 1e-6, um - cx, 1.0), np.inf)
        dw = np.where(dw > D_FACADE, dw, np.inf)
        zw = HC + (cy - vm) * dw / f
        wh = np.where(um > cx, right["h"], left["h"])
        wcol = np.where((um > cx)[:, None], right["colour"], left["colour"])
        hitw = (dw < D_FACADE + SIDE_WALL_LEN) & (zw >= 0) & (zw < wh) & (dw < dg)
        hitg = ~hitw & np.isfinite(dg)
        colm = np.zeros((m.sum(), 3), np.float32)
        pm = np.zeros((m.sum(), 3))
        if hitw.any():
            dd, zz = dw[hitw], zw[hitw]
            wc = wcol[hitw] * 0.62
            cellz = np.floor(zz / 3.0)
            celld = np.floor((dd - D_FACADE) / 2.4)
            win = (np.mod(zz, 3.0) > 1.0) & (np.mod(zz, 3.0) < 2.3) & \
                  (np.mod(dd - D_FACADE, 2.4) > 0.7) & (np.mod(dd - D_FACADE, 2.4) < 1.6) & \
                  (zz > 3.5)
            wc[win] = (0.13, 0.16, 0.2)
            wc *= (0.9 + 0.2 * hash01(cellz, celld, 3))[:, None]
            colm[hitw] = wc
            pm[hitw] = np.stack([xwall[hitw], dd, zz], -1)
        if hitg.any():
            dd = dg[hitg]
            xx = cam_x + (um[hitg] - cx) * dd / f
            colm[hitg] = ground_albedo(wd, xx, dd)
            pm[hitg] = np.stack([xx, dd, np.zeros_like(dd)], -1)
        sel = np.zeros(m.sum(), bool)
        sel[hitw | hitg] = True
        idx = np.flatnonzero(m)
        hit_idx = idx[sel]
        alb.reshape(-1, 3)[hit_idx] = colm[sel]
        P.reshape(-1, 3)[hit_idx] = pm[sel]
        todo.reshape(-1)[hit_idx] = False

    # Skyline and sky for everything left.
    x2 = cam_x + (u[todo] - cx) * D_SKYLINE / f
    z2 = HC + (cy - v[todo]) * D_SKYLINE / f
    si = np.clip(((x2 + wd.sky_off) * wd.sky_res).astype(np.int64), 0, len(wd.sky_h) - 1)
    sk = z2 < wd.sky_h[si]
    col = np.zeros((todo.sum(), 3), np.float32)
    col[sk] = wd.sky_c[si[sk]]
    el = (cy - v[todo][~sk]) / f
    t = np.clip(el / 0.75, 0, 1)[:, None].astype(np.float32)
    skycol = (1 - t) * np.array([0.86, 0.89, 0.93], np.float32) + t * np.array(
        [0.38, 0.56, 0.86], np.float32)
    cxw = (cam_x + (u[todo][~sk] - cx) / f * wd.cloud_dist + wd.cloud_off) * wd.cloud_res
    cr = np.clip(el * wd.cloud_dist * 0.5, 0, 299)
    cl = bilinear(wd.clouds, cr, cxw)
    cover = np.clip((cl - 0.5) / 0.2, 0, 1)[:, None]
    skycol = skycol * (1 - 0.8 * cover) + 0.95 * cover * 0.8
    col[~sk] = skycol
    alb[todo] = col
    pt = np.zeros((todo.sum(), 3))
    pt[:, 0] = x2
    pt[:, 1] = D_SKYLINE
    pt[:, 2] = z2
    P[todo] = pt
    sky_m = np.zeros(todo.sum(), bool)
    sky_m[~sk] = True
    sky[todo] = sky_m
    skyline = np.zeros((hs, ws), bool)
    skyline[todo] = sk

    # Sprites, far to near.
    for s in wd.sprites:
        if abs(s["x"] - cam_x) > 40:
            continue
        sc = f / s["d"]
        x0, x1, z0, z1 = SPRITE_EXTENT[s["kind"]]
        u0 = int(np.floor(cx + (s["x"] + x0 - cam_x) * sc))
        u1 = int(np.ceil(cx + (s["x"] + x1 - cam_x) * sc))
        v0 = int(np.floor(cy - (z1 - HC) * sc))
        v1 = int(np.ceil(cy - (z0 - HC) * sc))
        u0, u1 = max(u0, 0), min(u1, ws)
        v0, v1 = max(v0, 0), min(v1, hs)
        if u1 <= u0 or v1 <= v0:
            continue
        uu, vv = u[v0:v1, u0:u1], v[v0:v1, u0:u1]
        m, c = render_sprite(s, uu, vv, cam_x, f, cx, cy, wd.tree_noise)
        if not m.any():
            continue
        sub = alb[v0:v1, u0:u1]
        sub[m] = c[m]
        emis[v0:v1, u0:u1][m] = 0
        sky[v0:v1, u0:u1][m] = False
        skyline[v0:v1, u0:u1][m] = False
        Pm = P[v0:v1, u0:u1]
        Pm[m] = np.stack([(uu[m] - cx) / sc + cam_x, np.full(m.sum(), s["d"]),
                          HC - (vv[m] - cy) / sc], -1)
    return alb, emis, P, sky, skyline


def downsample(img):
    h, w = img.shape[:2]
    return img.reshape(h // SS, SS, w // SS, SS, *img.shape[2:]).mean(axis=(1, 3))


def query_intrinsics():
    return F * QUERY_SCALE, CX + QUERY_SHIFT[0], CY + QUERY_SHIFT[1]


def render_day(wd, cam_x, query_camera=False):
    f, cx, cy = query_intrinsics() if query_camera else (F, CX, CY)
    alb, _, _, _, _ = render_scene(wd, cam_x, f, cx, cy)
    img = downsample(alb)
    # Mild vignetting, like a real lens.
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (H / 2)) ** 2
    img = img * (1.0 - 0.08 * r2)[:, :, None]
    return np.clip(img, 0, 1)


LAMP_RGB = np.array([1.0, 0.62, 0.28], np.float32)  # sodium-orange street lamps
AMBIENT_RGB = np.array([0.27, 0.31, 0.42], np.float32)  # bluish moonlight / sky glow
WINDOW_RGB = np.array([1.0, 0.8, 0.5], np.float32)
NIGHT_SKY_RGB = np.array([0.22, 0.26, 0.42], np.float32)


def render_night(wd, cam_x, rng):
    f, cx, cy = query_intrinsics()
    alb, emis, P, sky, skyline = render_scene(wd, cam_x, f, cx, cy)
    light = np.broadcast_to(AMBIENT_RGB, alb.shape).copy()
    near = [lp for lp in wd.lamp_pos if abs(lp[0] - cam_x) < 45]
    for lx, ld, lz in near:
        d2 = (P[..., 0] - lx) ** 2 + (P[..., 1] - ld) ** 2 + (P[..., 2] - lz) ** 2
        light += (0.9 / (1.0 + d2 / 20.0)).astype(np.float32)[..., None] * LAMP_RGB
    light[sky] = NIGHT_SKY_RGB
    light[skyline] = AMBIENT_RGB * 0.8
    lin = alb * light + 0.55 * emis[..., None] * WINDOW_RGB
    img = downsample(lin)
    # Exposure and gamma: much darker, crushed shadows.
    img = 1.2 * np.clip(img, 0, 1.5) ** 1.9
    # Lamp blobs (glow + halo) at the projected lamp heads.
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for lx, ld, lz in near:
        uu = cx + (lx - cam_x) * f / ld
        vv = cy - (lz - HC) * f / ld
        rad = 0.45 * f / ld
        if uu < -4 * rad or uu > W + 4 * rad or vv < -4 * rad or vv > H + 4 * rad:
            continue
        r2 = (xx - uu) ** 2 + (yy - vv) ** 2
        glow = (1.6 * np.exp(-r2 / (2 * (0.5 * rad) ** 2))
                + 0.5 * np.exp(-r2 / (2 * rad ** 2))
                + 0.12 * np.exp(-r2 / (2 * (3 * rad) ** 2)))
        img += glow[..., None] * np.array([1.0, 0.85, 0.6], np.float32)
    # Sensor noise: shot + read noise, some chroma noise.
    sig = np.sqrt(0.015 ** 2 + 0.0016 * np.clip(img, 0, 1))
    img = img + rng.normal(0, 1, (H, W, 1)).astype(np.float32) * sig \
        + rng.normal(0, 0.012, (H, W, 3)).astype(np.float32)
    return np.clip(img, 0, 1)


def query_positions():
    """Positions p_k (reference-step units) and advances v_k = p_{k+1} - p_k of the query.

    log2 of the cruising speed is log2(SPEED_MIN) + log2(SPEED_MAX / SPEED_MIN) * s_k**g,
    where s_k in [0, 1] is Gaussian-smoothed seeded noise rescaled to span [0, 1] (so the
    slowest and fastest moments are exactly SPEED_MIN and SPEED_MAX) and g is solved for
    so that the drive ends at P_END.  The speed is multiplied by a gate: 0 between the
    stop frames, a sin^2 ramp over STOP_RAMP advances either side, 1 elsewhere.
    """
    rng = np.random.default_rng([SEED, 3])
    n = N_QUERY - 1  # advances between consecutive frames
    pad = int(4 * SPEED_SMOOTH)
    white = rng.normal(0.0, 1.0, n + 2 * pad)
    t = np.arange(-pad, pad + 1)
    kern = np.exp(-0.5 * (t / SPEED_SMOOTH) ** 2)
    u = np.convolve(white, kern / kern.sum(), mode="valid")
    s = (u - u.min()) / (u.max() - u.min())
    gate = np.ones(n)
    s0, s1 = STOP_FIRST, STOP_FIRST + STOP_FRAMES - 1  # advances s0 .. s1-1 are 0
    gate[s0:s1] = 0.0
    ramp = np.sin(0.5 * np.pi * np.arange(1, STOP_RAMP + 1) / (STOP_RAMP + 1)) ** 2
    gate[s0 - STOP_RAMP:s0] = ramp[::-1]
    gate[s1:s1 + STOP_RAMP] = ramp
    lo, hi = np.log2(SPEED_MIN), np.log2(SPEED_MAX)

    def speeds(g):
        return 2.0 ** (lo + (hi - lo) * s ** g) * gate

    a, b = -3.0, 3.0  # bisection on log2(g): the distance falls as g grows
    for _ in range(100):
        m = 0.5 * (a + b)
        a, b = (m, b) if speeds(2.0 ** m).sum() > P_END - P_START else (a, m)
    v = speeds(2.0 ** (0.5 * (a + b)))
    p = P_START + np.concatenate([[0.0], np.cumsum(v)])
    assert len(p) == N_QUERY and np.all(np.diff(p) >= 0)
    assert 0.0 <= p.min() and p.max() <= N_FRAMES - 1, (p.min(), p.max())
    assert np.all(p[STOP_FIRST:STOP_FIRST + STOP_FRAMES] == p[STOP_FIRST])
    # No position sits on a rounding tie, so the nearest reference frame is unambiguous.
    assert np.abs(p - np.floor(p) - 0.5).min() > 1e-3
    return p, v


def query_places(p):
    """The reference frame nearest to each query position."""
    return np.floor(p + 0.5).astype(np.int64)


def encode_jpeg(img):
    arr = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr, "RGB").save(buf, format="JPEG", quality=JPEG_QUALITY, optimize=True)
    return buf.getvalue()


# ---------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------


def iso_to_ns(s):
    import datetime as dt

    t = dt.datetime.strptime(s, "%Y-%m-%dT%H:%M:%SZ")
    return calendar.timegm(t.timetuple()) * 1_000_000_000


def route_heading(s):
    return ROUTE_HEADING0 + ROUTE_SWING * np.sin(2 * np.pi * s / ROUTE_WAVE)


def route_xy(s):
    """East and north metres of arc length s (array) along the route, s = 0 at the origin.

    The heading is integrated with the trapezoid rule on a 5 cm grid (exact enough: the
    curve's radius is above 100 m)."""
    s = np.asarray(s, np.float64)
    lo, hi = min(0.0, float(s.min())) - 1.0, float(s.max()) + 1.0
    grid = np.arange(lo, hi + 0.05, 0.05)
    h = route_heading(grid)
    dx, dy = np.cos(h), np.sin(h)
    x = np.concatenate([[0.0], np.cumsum((dx[1:] + dx[:-1]) / 2 * 0.05)])
    y = np.concatenate([[0.0], np.cumsum((dy[1:] + dy[:-1]) / 2 * 0.05)])
    x0, y0 = np.interp(0.0, grid, x), np.interp(0.0, grid, y)
    return np.interp(s, grid, x) - x0, np.interp(s, grid, y) - y0


def enu_to_geodetic(e, n):
    """Latitude and longitude (degrees) of east-north metres about ORIGIN, at its altitude:
    through ECEF with pyproj (WGS 84), the local tangent plane rotated by hand."""
    from pyproj import Transformer

    lat0, lon0, alt0 = ORIGIN
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x0, y0, z0 = to_ecef.transform(lon0, lat0, alt0)
    la, lo = np.radians(lat0), np.radians(lon0)
    e, n = np.asarray(e), np.asarray(n)
    u = np.zeros_like(e)
    dx = -np.sin(lo) * e - np.sin(la) * np.cos(lo) * n + np.cos(la) * np.cos(lo) * u
    dy = np.cos(lo) * e - np.sin(la) * np.sin(lo) * n + np.cos(la) * np.sin(lo) * u
    dz = np.cos(la) * n + np.sin(la) * u
    lon, lat, _ = to_ecef.transform(x0 + dx, y0 + dy, z0 + dz, direction="INVERSE")
    return np.asarray(lat), np.asarray(lon)


def drive(p_frames, start_ns):
    """The continuous drive of a traverse whose frame k is at route position p_frames[k]
    (reference steps): position in steps at any time, linear between frames and
    continued at the first and last speed outside them."""
    period = 1_000_000_000 // FPS
    t_frames = start_ns + np.arange(len(p_frames)) * period

    def at(t):
        t = np.asarray(t, np.float64)
        p = np.interp(t, t_frames, p_frames)
        v0 = (p_frames[1] - p_frames[0]) / period
        v1 = (p_frames[-1] - p_frames[-2]) / period
        p = np.where(t < t_frames[0], p_frames[0] + (t - t_frames[0]) * v0, p)
        return np.where(t > t_frames[-1], p_frames[-1] + (t - t_frames[-1]) * v1, p)

    return at, t_frames


def gnss_fixes(p_frames, start_ns, rng):
    """(stamp ns, latitude, longitude, altitude) at GNSS_HZ from before the first frame to
    after the last, GNSS_SIGMA of noise per axis."""
    at, t_frames = drive(p_frames, start_ns)
    period = 1_000_000_000 // GNSS_HZ
    first = start_ns + int(GNSS_OFFSET_S * 1e9) - period
    t = np.arange(first, t_frames[-1] + 2 * period, period)
    x, y = route_xy(at(t) * STEP)
    x = x + rng.normal(0.0, GNSS_SIGMA, len(t))
    y = y + rng.normal(0.0, GNSS_SIGMA, len(t))
    lat, lon = enu_to_geodetic(x, y)
    alt = ORIGIN[2] + rng.normal(0.0, 1.5, len(t))
    return t.astype(np.int64), lat, lon, alt


def odometry(p_frames, start_ns):
    """(stamp ns, x, y, yaw) of wheel odometry at ODOM_HZ in its own frame (starting at 0,
    heading 0): the true increments scaled by ODOM_SCALE, turned by the true heading
    change plus ODOM_DRIFT rad/s of drift."""
    at, t_frames = drive(p_frames, start_ns)
    period = 1_000_000_000 // ODOM_HZ
    t = np.arange(start_ns - period, t_frames[-1] + 2 * period, period)
    s = at(t) * STEP
    ds = np.diff(s, prepend=s[0]) * ODOM_SCALE
    heading = route_heading(s) - route_heading(s[0]) + ODOM_DRIFT * (t - t[0]) / 1e9
    x = np.cumsum(ds * np.cos(heading))
    y = np.cumsum(ds * np.sin(heading))
    return t.astype(np.int64), x, y, heading


def stamp(t):
    t = int(t)
    return {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}


def write_mcap(path, jpegs, start_ns, fixes, odom=None, times=None, image_format="jpeg"):
    """The traverse's images (at FPS from start_ns, or at the log times given), GNSS fixes
    and (query) odometry, in log-time order."""
    from mcap_ros2.writer import Writer

    period = 1_000_000_000 // FPS
    if times is None:
        times = [start_ns + i * period for i in range(len(jpegs))]
    events = [(int(t), 0, i) for i, t in enumerate(times)]
    events += [(int(t), 1, j) for j, t in enumerate(fixes[0])]
    if odom is not None:
        events += [(int(t), 2, j) for j, t in enumerate(odom[0])]
    events.sort()
    with open(path, "wb") as fh:
        writer = Writer(fh)
        image_schema = writer.register_msgdef(SCHEMA_NAME, COMPRESSED_IMAGE_MSGDEF)
        fix_schema = writer.register_msgdef("sensor_msgs/msg/NavSatFix", NAVSATFIX_MSGDEF)
        odom_schema = writer.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY_MSGDEF) if odom is not None else None
        seq = [0, 0, 0]
        for t, kind, j in events:
            if kind == 0:
                msg = {"header": {"stamp": stamp(t), "frame_id": "camera"}, "format": image_format, "data": jpegs[j]}
                topic, schema = TOPIC, image_schema
            elif kind == 1:
                cov = [GNSS_SIGMA ** 2, 0, 0, 0, GNSS_SIGMA ** 2, 0, 0, 0, 1.5 ** 2]
                msg = {"header": {"stamp": stamp(t), "frame_id": "gnss"},
                       "status": {"status": 0, "service": 1},
                       "latitude": float(fixes[1][j]), "longitude": float(fixes[2][j]),
                       "altitude": float(fixes[3][j]), "position_covariance": cov,
                       "position_covariance_type": 2}
                topic, schema = GNSS_TOPIC, fix_schema
            else:
                _, x, y, yaw = odom
                msg = {"header": {"stamp": stamp(t), "frame_id": "odom"}, "child_frame_id": "base_link",
                       "pose": {"pose": {"position": {"x": float(x[j]), "y": float(y[j]), "z": 0.0},
                                         "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw[j] / 2)),
                                                         "w": float(np.cos(yaw[j] / 2))}},
                                "covariance": [0.0] * 36},
                       "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                           "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                 "covariance": [0.0] * 36}}
                topic, schema = ODOM_TOPIC, odom_schema
            writer.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=seq[kind])
            seq[kind] += 1
        writer.finish()


def write_positions_csv(path, p_frames, rng):
    """A folder's positions, one row per file: the true place plus GNSS-like noise."""
    x, y = route_xy(np.asarray(p_frames) * STEP)
    x = x + rng.normal(0.0, GNSS_SIGMA, len(x))
    y = y + rng.normal(0.0, GNSS_SIGMA, len(y))
    lat, lon = enu_to_geodetic(x, y)
    with open(path, "w", newline="\n") as fh:
        fh.write("frame,latitude,longitude\n")
        for k in range(len(x)):
            fh.write(f"{k},{lat[k]:.9f},{lon[k]:.9f}\n")


def read_mcap(path):
    """Read back (log_time, header stamp ns, frame_id, format, bytes) tuples."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summ = reader.get_summary()
        chans = [c for c in summ.channels.values() if c.topic == TOPIC]
        assert len(chans) == 1, chans
        assert chans[0].message_encoding == "cdr"
        sch = summ.schemas[chans[0].schema_id]
        assert sch.name == SCHEMA_NAME and sch.encoding == "ros2msg", sch
        for _, _, m, ros in reader.iter_decoded_messages(topics=[TOPIC]):
            st = ros.header.stamp.sec * 1_000_000_000 + ros.header.stamp.nanosec
            out.append((m.log_time, st, ros.header.frame_id, ros.format, bytes(ros.data)))
    return out


def thumbs(jpegs):
    t = []
    for b in jpegs:
        g = Image.open(io.BytesIO(b)).convert("L").resize((16, 12), Image.BOX)
        a = np.asarray(g, np.float64).ravel()
        a = (a - a.mean()) / (a.std() + 1e-9)
        t.append(a / np.sqrt(a.size))
    return np.stack(t)


def recall_at_1(tq, tr, places):
    best = (tq @ tr.T).argmax(1)
    return np.abs(best - places) <= GT_RADIUS


def self_check(ref_jpegs, qry_jpegs, geom_jpegs, places):
    """Cheap sanity numbers; camal itself uses CNN features, not thumbnails."""
    tr, tq = thumbs(ref_jpegs), thumbs(qry_jpegs)
    hits = recall_at_1(tq, tr, places)
    hits_geom = recall_at_1(thumbs(geom_jpegs), tr, places)
    nq = len(hits)
    stop = slice(STOP_FIRST, STOP_FIRST + STOP_FRAMES)
    n = len(ref_jpegs)
    rr = tr @ tr.T
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    far = np.abs(ii - jj) > 5
    i_max, j_max = np.unravel_index(np.where(far, rr, -np.inf).argmax(), rr.shape)
    adj = np.array([rr[i, i + 1] for i in range(n - 1)])
    print("self-check (16x12 grey thumbnails, per-image standardised NCC):")
    print(f"  query->reference R@1 (within +-{GT_RADIUS}): {hits.mean():.3f} ({hits.sum()}/{nq}); "
          f"during the stop: {hits[stop].sum()}/{STOP_FRAMES}")
    print(f"  same, query camera but daylight (no condition change): {hits_geom.mean():.3f} "
          f"({hits_geom.sum()}/{nq})")
    mr = np.mean([np.asarray(Image.open(io.BytesIO(b)).convert("L")).mean() for b in ref_jpegs])
    mq = np.mean([np.asarray(Image.open(io.BytesIO(b)).convert("L")).mean() for b in qry_jpegs])
    print(f"  mean grey level: reference {mr:.1f}, query {mq:.1f} (of 255)")
    print(f"  reference vs reference, |i-j|>5: max corr {rr[i_max, j_max]:.3f} "
          f"(frames {i_max},{j_max}); pairs > 0.9: {int((far & (rr > 0.9)).sum() // 2)}")
    print(f"  consecutive reference frames: mean corr {adj.mean():.3f}, min {adj.min():.3f}")
    return hits.mean(), rr[i_max, j_max]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                   "..", "sample_logs"),
                    help="output folder (default: <repo>/sample_logs)")
    ap.add_argument("--positions-only", action="store_true",
                    help="keep the JPEGs already in the output folder and rewrite only the MCAP logs "
                         "and position CSVs (positions, GNSS and odometry do not depend on the rendering)")
    args = ap.parse_args()
    out = os.path.normpath(args.out)

    rng = np.random.default_rng(SEED)
    qpos, qadv = query_positions()
    places = query_places(qpos)
    if args.positions_only:
        ref_jpegs, qry_jpegs = [], []
        for sub, jp, n in (("reference", ref_jpegs, N_FRAMES), ("query", qry_jpegs, N_QUERY)):
            for i in range(n):
                with open(os.path.join(out, sub, f"frame-{i:05d}.jpg"), "rb") as fh:
                    jp.append(fh.read())
        write_positions(out, ref_jpegs, qry_jpegs, qpos)
        return
    wd = build_world(rng)

    ref_jpegs, qry_jpegs = [], []
    for i in range(N_FRAMES):
        ref_jpegs.append(encode_jpeg(render_day(wd, X_START + i * STEP)))
        if (i + 1) % 50 == 0:
            print(f"rendered reference {i + 1}/{N_FRAMES}", file=sys.stderr)
    for k in range(N_QUERY):
        # New sensor noise every frame, also while the camera stands still.
        noise_rng = np.random.default_rng([SEED, 2, k])
        qry_jpegs.append(encode_jpeg(render_night(wd, X_START + qpos[k] * STEP, noise_rng)))
        if (k + 1) % 50 == 0:
            print(f"rendered query {k + 1}/{N_QUERY}", file=sys.stderr)

    for sub, jp in (("reference", ref_jpegs), ("query", qry_jpegs)):
        d = os.path.join(out, sub)
        if os.path.isdir(d):
            shutil.rmtree(d)
        os.makedirs(d)
        for i, b in enumerate(jp):
            with open(os.path.join(d, f"frame-{i:05d}.jpg"), "wb") as fh:
                fh.write(b)
    with open(os.path.join(out, "ground_truth.csv"), "w", newline="\n") as fh:
        fh.write("query_index,reference_indices\n")
        for k in range(N_QUERY):
            c = places[k]
            refs = range(max(0, c - GT_RADIUS), min(N_FRAMES, c + GT_RADIUS + 1))
            fh.write(f"{k},{';'.join(str(r) for r in refs)}\n")
    write_positions(out, ref_jpegs, qry_jpegs, qpos)
    print(f"frames: reference {N_FRAMES}, query {N_QUERY}, {W}x{H}, step {STEP:.3f} m, "
          f"{len(wd.buildings)} buildings, {len(wd.gaps)} side streets")
    cruise = np.ones(N_QUERY - 1, bool)
    cruise[STOP_FIRST - STOP_RAMP:STOP_FIRST + STOP_FRAMES - 1 + STOP_RAMP] = False
    print(f"query drive: p from {qpos[0]:.2f} to {qpos[-1]:.2f} reference steps; cruising speed "
          f"{qadv[cruise].min():.2f}..{qadv[cruise].max():.2f} (mean {qadv[cruise].mean():.2f}) "
          f"reference frames per query frame")
    print(f"  stop: query frames {STOP_FIRST}..{STOP_FIRST + STOP_FRAMES - 1} at p = "
          f"{qpos[STOP_FIRST]:.2f} (reference {places[STOP_FIRST]}); braking from query frame "
          f"{STOP_FIRST - STOP_RAMP}, cruising again from {STOP_FIRST + STOP_FRAMES - 1 + STOP_RAMP}")
    # Self-check only: the query cameras rendered in daylight (not written to disk).
    geom_jpegs = [encode_jpeg(render_day(wd, X_START + qpos[k] * STEP, query_camera=True))
                  for k in range(N_QUERY)]
    self_check(ref_jpegs, qry_jpegs, geom_jpegs, places)


def write_positions(out, ref_jpegs, qry_jpegs, qpos):
    """The MCAP logs (images, GNSS, the query's odometry) and the folders' position CSVs,
    read back and checked."""
    starts = {"reference": iso_to_ns(REF_START), "query": iso_to_ns(QUERY_START)}
    p_frames = {"reference": np.arange(N_FRAMES, dtype=np.float64), "query": np.asarray(qpos)}
    for j, (sub, jp) in enumerate((("reference", ref_jpegs), ("query", qry_jpegs))):
        fixes = gnss_fixes(p_frames[sub], starts[sub], np.random.default_rng([SEED, 5, j]))
        odom = odometry(p_frames[sub], starts[sub]) if sub == "query" else None
        write_mcap(os.path.join(out, f"{sub}.mcap"), jp, starts[sub], fixes, odom)
        write_positions_csv(os.path.join(out, f"{sub}_positions.csv"), p_frames[sub],
                            np.random.default_rng([SEED, 6, j]))
        print(f"{sub}: {len(fixes[0])} GNSS fixes at {GNSS_HZ} Hz"
              + (f", {len(odom[0])} odometry poses at {ODOM_HZ} Hz" if odom else ""))

    # Read back and verify.
    period = 1_000_000_000 // FPS
    for sub, jp in (("reference", ref_jpegs), ("query", qry_jpegs)):
        msgs = read_mcap(os.path.join(out, f"{sub}.mcap"))
        assert len(msgs) == len(jp), (sub, len(msgs))
        for i, (lt, st, fid, fmt, data) in enumerate(msgs):
            assert lt == st == starts[sub] + i * period, (sub, i, lt, st)
            assert fid == "camera" and fmt == "jpeg" and data == jp[i], (sub, i)
        im = Image.open(io.BytesIO(msgs[0][4]))
        im.load()
        assert im.size == (W, H) and im.mode == "RGB", (im.size, im.mode)
        size = os.path.getsize(os.path.join(out, f"{sub}.mcap"))
        print(f"{sub}.mcap: {len(msgs)} images, {size} bytes, first stamp {msgs[0][0]} ns, "
              f"JPEG {im.size[0]}x{im.size[1]} {im.mode}")


if __name__ == "__main__":
    main()
