"""Checks camal's positions against an independent implementation: the fixes as
make_position_logs.py wrote them (truth.json), put in east-north-up metres about the
reference's first fix with pyproj (WGS 84 through ECEF), interpolated to each frame's
stamp with numpy. Then reads results.mcap with the official mcap reader and checks
/camal/location against its JSON Schema (jsonschema) and the answers' positions.

    python check_positions.py OUT_DIR TRUTH_JSON REFERENCE_LOG QUERY_LOG
"""

import csv
import json
import math
import os
import sys

import jsonschema
import numpy as np
from mcap.reader import make_reader
from pyproj import Transformer

MAX_GAP_NS = 2_000_000_000


def enu(origin, lat, lon, alt):
    t = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x0, y0, z0 = t.transform(origin[1], origin[0], origin[2])
    x, y, z = t.transform(np.asarray(lon), np.asarray(lat), np.full(len(lat), alt))
    la, lo = math.radians(origin[0]), math.radians(origin[1])
    dx, dy, dz = x - x0, y - y0, z - z0
    e = -math.sin(lo) * dx + math.cos(lo) * dy
    n = -math.sin(la) * math.cos(lo) * dx - math.sin(la) * math.sin(lo) * dy + math.cos(la) * dz
    return e, n


def track_at(stamps, e, n, t):
    """Linear between the fixes around t; None outside them or across a gap."""
    stamps = np.asarray(stamps)
    i = np.searchsorted(stamps, t, side="left")
    if i < len(stamps) and stamps[i] == t:
        return e[i], n[i]
    if i == 0 or i == len(stamps):
        return None
    if t - stamps[i - 1] > MAX_GAP_NS or stamps[i] - t > MAX_GAP_NS:
        return None
    return float(np.interp(t, stamps, e)), float(np.interp(t, stamps, n))


def main():
    out, truth_path, ref_name, qry_name = sys.argv[1:5]
    truth = json.load(open(truth_path))
    ref, qry = truth["logs"][ref_name], truth["logs"][qry_name]
    # The reference's first fix is the origin (at its altitude, as the fixes carry it).
    origin = (ref["latitude"][0], ref["longitude"][0], truth["origin"][2])
    re, rn = enu(origin, ref["latitude"], ref["longitude"], truth["origin"][2])
    qe, qn = enu(origin, qry["latitude"], qry["longitude"], truth["origin"][2])
    rows = list(csv.DictReader(open(os.path.join(out, "matches.csv"))))
    assert rows, "no rows"
    checked = 0
    for r in rows:
        q = track_at(qry["stamps"], qe, qn, int(r["query_stamp_ns"]))
        a = track_at(ref["stamps"], re, rn, int(r["reference_stamp_ns"]))
        if q is None:
            assert r["query_x"] == "" and r["error_m"] == "", r
            continue
        assert abs(float(r["query_x"]) - q[0]) < 2e-3 and abs(float(r["query_y"]) - q[1]) < 2e-3, (r, q)
        assert a is not None, r
        assert abs(float(r["reference_x"]) - a[0]) < 2e-3 and abs(float(r["reference_y"]) - a[1]) < 2e-3, (r, a)
        assert abs(float(r["error_m"]) - math.hypot(q[0] - a[0], q[1] - a[1])) < 3e-3, r
        checked += 1
    assert checked > len(rows) // 2, (checked, len(rows))

    # /camal/location: a foxglove.LocationFix per answer, valid against the schema the
    # file declares, at the answer's reference position.
    with open(os.path.join(out, "results.mcap"), "rb") as f:
        reader = make_reader(f)
        fixes = []
        for schema, channel, message in reader.iter_messages(topics=["/camal/location"]):
            assert schema.name == "foxglove.LocationFix" and schema.encoding == "jsonschema", schema
            assert channel.message_encoding == "json"
            obj = json.loads(message.data)
            jsonschema.validate(obj, json.loads(schema.data))
            for k in ["timestamp", "frame_id", "latitude", "longitude", "altitude", "color"]:
                assert k in obj, obj
            fixes.append((message.log_time, obj))
    by_stamp = {int(r["query_stamp_ns"]): r for r in rows}
    assert len(fixes) >= checked, (len(fixes), checked)
    for log_time, obj in fixes:
        r = by_stamp[log_time]
        e, n = enu(origin, [obj["latitude"]], [obj["longitude"]], truth["origin"][2])
        assert abs(e[0] - float(r["reference_x"])) < 5e-3 and abs(n[0] - float(r["reference_y"])) < 5e-3, (obj, r)
        c = obj["color"]
        assert (c["g"] > c["r"]) or (c["r"] > c["g"]), c
    print(f"checked {checked} answers' positions and {len(fixes)} /camal/location messages")


if __name__ == "__main__":
    main()
