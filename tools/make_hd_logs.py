"""Write camera-size drive logs for `camal bench --log`: what real robots record.

Every figure of camal's own data comes from small frames (the sample drive is 192x144,
nordland-dev 64x32); real cameras record 1280x720 to 1920x1200. This renders the sample
drive's night query (tools/make_sample_logs.py: the same procedural street, lamps, shot
and read noise) at camera resolution, natively (no upscaling: facade texture, window
grids, trees and noise at every pixel), and writes each resolution as two ROS 2 logs
with the official writer (mcap-ros2-support):

  OUT/query-1080p-jpeg.mcap   sensor_msgs/msg/CompressedImage, 1920x1080 JPEG, quality 90
                              (Pillow/libjpeg, 4:2:0, as camera drivers and
                              compressed_image_transport write): about 500 KB a frame
  OUT/query-1080p-bgr8.mcap   sensor_msgs/msg/Image, 1920x1080 bgr8: 6.2 MB a frame
  OUT/query-720p-jpeg.mcap    the same at 1280x720 (rendered at 720p): about 250 KB
  OUT/query-720p-bgr8.mcap    2.7 MB a frame

All at 30 Hz, FRAMES frames each (query frames 0.. of the sample drive), in
zstd-compressed chunks with CRCs: the official writers' defaults (rosbag2's MCAP plugin
too, unless a profile says otherwise). --uncompressed writes plain chunks, as rosbag2's
"fastwrite" profile does (names end in -plain), to measure the decoding apart from the
log's own decompression. Deterministic: the same seeds as the sample drive. About 1.5 s
to render a 1080p frame and 0.7 s a 720p one, so the default 90 frames take about 4
minutes on one core.

Usage: python3 tools/make_hd_logs.py OUT [--frames 90] [--uncompressed] [--only 1080p|720p]
"""

import argparse
import io
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_sample_logs as sample  # noqa: E402

HZ = 30
IMAGE_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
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


def at_resolution(w, h):
    """Point the sample renderer at a w x h camera with the sample's field of view."""
    sample.W, sample.H, sample.SS = w, h, 1
    sample.F = 0.866 * w
    sample.CX, sample.CY = w / 2.0, 0.595 * h


def frames(wd, n, w, h):
    at_resolution(w, h)
    qpos, _ = sample.query_positions()
    for k in range(n):
        rng = np.random.default_rng([sample.SEED, 2, k])
        img = sample.render_night(wd, sample.X_START + qpos[k] * sample.STEP, rng)
        yield np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def write(path, messages, schema_name, msgdef, compressed):
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    start = sample.iso_to_ns(sample.QUERY_START)
    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD if compressed else CompressionType.NONE)
        schema = writer.register_msgdef(schema_name, msgdef)
        for i, body in enumerate(messages):
            t = start + i * (1_000_000_000 // HZ)
            msg = {"header": {"stamp": sample.stamp(t), "frame_id": "camera"}, **body}
            writer.write_message("/camera/image", schema, msg, log_time=t, publish_time=t, sequence=i)
        writer.finish()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--uncompressed", action="store_true", help="plain chunks (file names end in -plain)")
    ap.add_argument("--only", choices=["1080p", "720p"])
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    wd = sample.build_world(np.random.default_rng(sample.SEED))

    suffix = "-plain" if args.uncompressed else ""
    for name, (w, h) in (("1080p", (1920, 1080)), ("720p", (1280, 720))):
        if args.only not in (None, name):
            continue
        rendered = list(frames(wd, args.frames, w, h))
        jpegs = []
        for arr in rendered:
            buf = io.BytesIO()
            Image.fromarray(arr, "RGB").save(buf, format="JPEG", quality=90)
            jpegs.append(buf.getvalue())
        path = os.path.join(args.out, f"query-{name}-jpeg{suffix}.mcap")
        write(path, ({"format": "jpeg", "data": j} for j in jpegs), "sensor_msgs/msg/CompressedImage",
              sample.COMPRESSED_IMAGE_MSGDEF, not args.uncompressed)
        print(f"{path}: {args.frames} frames {w}x{h} JPEG q90, {np.mean([len(j) for j in jpegs]) / 1024:.0f} KB a frame")
        raw = ({"height": h, "width": w, "encoding": "bgr8", "is_bigendian": 0, "step": w * 3,
                "data": np.ascontiguousarray(arr[:, :, ::-1]).tobytes()} for arr in rendered)
        path = os.path.join(args.out, f"query-{name}-bgr8{suffix}.mcap")
        write(path, raw, "sensor_msgs/msg/Image", IMAGE_MSGDEF, not args.uncompressed)
        print(f"{path}: {args.frames} frames {w}x{h} bgr8")


if __name__ == "__main__":
    main()
