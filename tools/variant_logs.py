"""Writes each drive variant that `cargo run --release --example drive_variants` made as a
pair of MCAP logs, as a robot records them: the frames as ROS 2 CompressedImage
(`/camera/image/compressed`) at the variant's frame times, GNSS (`/gnss`,
sensor_msgs/NavSatFix at 5 Hz, not at frame times, about 1 m of noise per axis) in both,
and in the query wheel odometry (`/odom`, nav_msgs/Odometry at 20 Hz, over-reading
distance by 3 % with a slow heading drift). Positions come from the variant's
`route.csv` (true metres along its synthetic route, detours off it), placed on the earth
about the sample logs' origin with pyproj.

    cargo run --release --example drive_variants -- \\
        ../shared/data/nordland-dev/summer ../shared/data/nordland-dev/winter /tmp/variants 1
    python3 tools/variant_logs.py /tmp/variants --reference ../shared/data/nordland-dev/summer
    python3 tools/eval_variants.py /tmp/variants --mcap --radius 25 [--odometry]

Needs numpy, pyproj and mcap-ros2-support (see tools/make_sample_logs.py). Each variant
folder gains reference.mcap and query.mcap; the same seed gives the same files.
"""

import argparse
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_sample_logs as sample  # noqa: E402  (the sample logs' writer and geodesy)

REFERENCE_START_NS = 1_717_236_000_000_000_000  # 2024-06-01T10:00:00Z
QUERY_START_NS = 1_733_047_200_000_000_000  # 2024-12-01T10:00:00Z
GNSS_SIGMA = 1.0


def read_route(path):
    """traverse -> (times s, x, y) arrays, in frame order."""
    rows = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            rows.setdefault(r["traverse"], []).append((int(r["frame"]), float(r["t_s"]), float(r["x"]), float(r["y"])))
    out = {}
    for traverse, v in rows.items():
        v.sort()
        a = np.array([x[1:] for x in v], np.float64)
        out[traverse] = (a[:, 0], a[:, 1], a[:, 2])
    return out


def at(t, times, x, y):
    """Position at times t: linear between frames, held outside them."""
    return np.interp(t, times, x), np.interp(t, times, y)


def fixes(start_ns, times, x, y, rng):
    period = 1.0 / sample.GNSS_HZ
    t = np.arange(times[0] - period + sample.GNSS_OFFSET_S, times[-1] + 2 * period, period)
    px, py = at(t, times, x, y)
    px = px + rng.normal(0.0, GNSS_SIGMA, len(t))
    py = py + rng.normal(0.0, GNSS_SIGMA, len(t))
    lat, lon = sample.enu_to_geodetic(px, py)
    alt = sample.ORIGIN[2] + rng.normal(0.0, 1.5, len(t))
    return (start_ns + np.round(t * 1e9)).astype(np.int64), lat, lon, alt


def odometry(start_ns, times, x, y):
    """Wheel odometry in its own frame: true increments over-read by ODOM_SCALE, turned by
    the true heading change plus ODOM_DRIFT rad/s."""
    period = 1.0 / sample.ODOM_HZ
    t = np.arange(times[0] - period, times[-1] + 2 * period, period)
    px, py = at(t, times, x, y)
    dx, dy = np.diff(px, prepend=px[0]), np.diff(py, prepend=py[0])
    ds = np.hypot(dx, dy) * sample.ODOM_SCALE
    heading = np.arctan2(dy, dx)
    # Where the robot stands, its heading is the last one it moved in.
    moving = ds > 1e-6
    idx = np.where(moving, np.arange(len(t)), 0)
    np.maximum.accumulate(idx, out=idx)
    heading = heading[idx]
    heading = heading - heading[0] + sample.ODOM_DRIFT * (t - t[0])
    ox = np.cumsum(ds * np.cos(heading))
    oy = np.cumsum(ds * np.sin(heading))
    return (start_ns + np.round(t * 1e9)).astype(np.int64), ox, oy, heading


def frames(folder):
    files = sorted(f for f in os.listdir(folder) if f.lower().endswith((".png", ".jpg", ".jpeg")))
    data = [open(os.path.join(folder, f), "rb").read() for f in files]
    fmt = "png" if files and files[0].lower().endswith(".png") else "jpeg"
    return data, fmt


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variants", help="the folder drive_variants wrote")
    ap.add_argument("--reference", required=True, help="the original reference folder (variants that keep it whole use it)")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    for name in sorted(os.listdir(a.variants)):
        d = os.path.join(a.variants, name)
        route = os.path.join(d, "route.csv")
        if not os.path.isfile(route):
            continue
        rng = np.random.default_rng([a.seed, sum(map(ord, name))])
        drives = read_route(route)
        ref_dir = os.path.join(d, "reference") if os.path.isdir(os.path.join(d, "reference")) else a.reference
        for traverse, folder, start, with_odom in (("reference", ref_dir, REFERENCE_START_NS, False),
                                                   ("query", os.path.join(d, "query"), QUERY_START_NS, True)):
            times, x, y = drives[traverse]
            images, fmt = frames(folder)
            if folder == a.reference and len(images) > len(times):
                # A variant made on the first frames of longer traverses.
                images = images[:len(times)]
            if len(images) != len(times):
                sys.exit(f"error: {folder} has {len(images)} frames, {route} lists {len(times)} for the {traverse}")
            stamps = (start + np.round(times * 1e9)).astype(np.int64)
            odom = odometry(start, times, x, y) if with_odom else None
            sample.write_mcap(os.path.join(d, f"{traverse}.mcap"), images, start, fixes(start, times, x, y, rng),
                              odom, times=stamps, image_format=fmt)
        print(f"{name}: {len(drives['reference'][0])} reference and {len(drives['query'][0])} query frames", flush=True)


if __name__ == "__main__":
    main()
