"""Opens a recording camal wrote with the official rerun-sdk (0.36.3) and checks what
camal promises of it: every per-frame entity with one row per query frame, pictures
logged only when they change, a failure entry at every wrong frame, the log's own
clock as the `log_time` timeline (equal to the query log's message log times, read
with the `mcap` package), the end-of-run views, and the review layout (blueprint).
Run by tests/rerun.rs when CAMAL_PYTHON names a venv's python with rerun-sdk."""

import argparse
import sys

# Exit status meaning "cannot check here" (the Rust test then skips with this script's
# message), as opposed to a failed check.
CANNOT_CHECK = 77


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--queries", type=int, required=True)
    ap.add_argument("--layers", nargs="+", required=True)
    ap.add_argument("--log", help="the query MCAP log: log_time must equal its message log times")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--map", choices=["geo", "map"], help="the run had positions: geodetic (geo) or local (map)")
    args = ap.parse_args()

    try:
        import datafusion  # noqa: F401  (the recording reader's tables need it)
        from rerun.experimental import RrdReader
    except ImportError:
        print("rerun-sdk's reader needs the [datafusion] extra: pip install 'rerun-sdk[datafusion]==0.36.3'")
        return CANNOT_CHECK

    reader = RrdReader(args.path)
    assert len(reader.recordings()) == 1, reader.recordings()
    rec = reader.stream().collect()
    table = rec.reader(index="frame").to_arrow_table()
    static = rec.reader(index=None).to_arrow_table()

    def columns(tbl, entity):
        return [c for c in tbl.column_names if c.split(":")[0] == "/" + entity]

    def frames_of(tbl, entity):
        """The `frame` values at which any of the entity's components is set."""
        # Static components (a series' style) show in every row: only temporal ones count.
        cols = [c for c in columns(tbl, entity) if tbl is static or c not in static.column_names]
        assert cols, f"no columns for /{entity}; have {sorted(set(c.split(':')[0] for c in tbl.column_names))}"
        frame = tbl.column("frame").to_pylist()
        data = [tbl.column(c) for c in cols]
        return [frame[i] for i in range(tbl.num_rows) if any(d[i].is_valid for d in data)]

    def values(entity, component):
        col = table.column(f"/{entity}:{component}")
        frame = table.column("frame").to_pylist()
        return {frame[i]: v for i, v in enumerate(col.to_pylist()) if v is not None}

    per_frame = ["query/image", "query/frame", "query/caption", "match/reference/frame", "match/reference/caption", "match/truth/frame",
                 "match/candidates/frames", "match/score", "match/runner_up", "match/margin",
                 "match/correct", "match/reference_index", "match/truth_index", "eval/similarity/cursor"]
    per_frame += [f"query/attention/{l}/{part}" for l in args.layers for part in ["heat", "boxes"]]
    per_frame += [f"timing/{s}" for s in ["decode", "cnn", "regions", "vlad", "match", "sequence", "queued"]]
    expected = list(range(args.queries))
    for e in per_frame:
        got = sorted(set(frames_of(table, e)))
        assert got == expected, f"/{e}: frames {got[:5]}... ({len(got)}), expected 0..{args.queries - 1}"

    # Pictures of references are logged when they change, never more than once a frame.
    for e in ["match/reference/image", "match/truth/image", "match/candidates/0"]:
        n = len(frames_of(table, e))
        assert 1 <= n <= args.queries, f"/{e}: {n} pictures"

    # Correctness: 0/1 per frame; a wrong-match marker and a failure entry at each 0.
    correct = values("match/correct", "Scalars:scalars")
    wrong = sorted(f for f, v in correct.items() if v[0] == 0.0)
    assert sorted(frames_of(table, "match/wrong")) == wrong, "match/wrong marks exactly the wrong frames"
    failures = frames_of(table, "eval/failures")
    missing = sorted(set(wrong) - set(failures))
    assert not missing, f"wrong frames without a failure entry: {missing[:10]}"
    for f, text in values("eval/failures", "TextLog:text").items():
        assert text[0].startswith("query "), text

    # The attention boxes are in image pixels (labels sit on them), inside the image.
    import numpy as np
    for l in args.layers:
        for centres in values(f"query/attention/{l}/boxes", "Boxes2D:centers").values():
            c = np.array(centres)
            assert (c >= 0).all() and c[:, 0].max() > 20, f"{l}: boxes not in image pixels: {c[:3]}"

    # The log's own clock, not the processing clock.
    assert "log_time" in table.column_names, table.column_names
    if args.log:
        from mcap.reader import make_reader
        with open(args.log, "rb") as f:
            # The camera's messages: the log also carries GNSS and odometry.
            stamps = [m.log_time for sc, _, m in make_reader(f).iter_messages(log_time_order=True) if "Image" in sc.name]
        want = stamps[:: args.every][: args.queries]
        got = {}
        image_col = table.column("/query/image:EncodedImage:blob")
        for i, (fr, t) in enumerate(zip(table.column("frame").to_pylist(), table.column("log_time").cast("int64").to_pylist())):
            if image_col[i].is_valid:
                got[fr] = t
        assert [got[f] for f in expected] == want, f"log_time {list(got.values())[:3]} vs log {want[:3]}"

    # End-of-run views.
    for e in ["eval/pr_curve/grid", "eval/pr_curve/ticks", "eval/pr_curve/legend", "eval/summary"]:
        assert columns(static, e), f"/{e} missing"
    summary = [v for v in static.column("/eval/summary:TextDocument:text").to_pylist() if v][0][0]
    assert "Worst stretches" in summary or "No wrong matches" in summary, summary
    legend = [v for v in static.column("/eval/pr_curve/legend:Points2D:labels").to_pylist() if v][0]
    assert any("AUC-PR" in s for s in legend), legend
    # The score matrix grows with the drive: several snapshots, with the path and truth.
    for e in ["eval/similarity", "eval/similarity/path", "eval/similarity/truth"]:
        n = len(frames_of(table, e))
        assert n >= 2, f"/{e}: {n} snapshots"

    if args.map:
        # The route (static), where each query is, the answers so far, the error series.
        assert columns(static, f"{args.map}/route"), f"/{args.map}/route missing"
        got = sorted(set(frames_of(table, f"{args.map}/query")))
        assert got == expected, f"/{args.map}/query: frames {got[:5]}... ({len(got)})"
        assert sorted(set(frames_of(table, "eval/error_m"))) == expected, "eval/error_m per frame"
        kind = "GeoPoints" if args.map == "geo" else "Points2D"
        field = "positions"
        answers = [v for v in table.column(f"/{args.map}/answers:{kind}:{field}").to_pylist() if v]
        assert len(answers) >= 2 and len(answers[-1]) == args.queries, (len(answers), len(answers[-1]))
        for f, text in values("eval/failures", "TextLog:text").items():
            if f in wrong:
                assert " m away" in text[0], text

    check_blueprint(reader, args.map)
    print(f"ok: {len(per_frame)} per-frame entities x {args.queries} frames, {len(wrong)} wrong frames listed, blueprint checked")


def check_blueprint(reader, map_origin=None):
    """The review layout: the views camal promises, side panels collapsed, the `frame`
    timeline selected."""
    blueprints = reader.blueprints()
    assert len(blueprints) == 1, blueprints
    bp = reader.stream(store=blueprints[0]).collect().reader(index="blueprint").to_arrow_table()
    cell = {c: next((v for v in bp.column(c).to_pylist() if v is not None), None) for c in bp.column_names}
    views = {}
    for c, v in cell.items():
        if c.endswith(":ViewBlueprint:space_origin"):
            path = c.split(":")[0]
            views[(cell[f"{path}:ViewBlueprint:class_identifier"][0], v[0])] = cell[f"{path}:ViewBlueprint:display_name"][0]
    for view in [("2D", "/query"), ("2D", "/match/reference"), ("2D", "/match/truth"), ("2D", "/match/candidates"),
                 ("2D", "/eval/similarity"), ("2D", "/eval/pr_curve"), ("TextLog", "/eval/failures"),
                 ("TextDocument", "/eval/summary")] + ([("Map" if map_origin == "geo" else "2D", "/" + map_origin)]
                                                        if map_origin else []):
        assert view in views, f"no {view} view; have {sorted(views)}"
    series = {cell[c.replace("ViewBlueprint:display_name", "")[:-1] + "/ViewContents:ViewContents:query"][0]
              for c, v in cell.items() if c.endswith(":ViewBlueprint:display_name")
              and cell[c.replace("display_name", "class_identifier")][0] == "TimeSeries"}
    for first in ["+ match/score", "+ match/correct", "+ match/reference_index", "+ timing/**", "+ timing/queued"]:
        assert first in series, f"no time series view starting with {first}; have {sorted(series)}"
    collapsed = 2  # PanelState: 1 hidden, 2 collapsed, 3 expanded
    for panel in ["blueprint_panel", "selection_panel", "time_panel"]:
        key = f"/{panel}:{'TimePanelBlueprint' if panel == 'time_panel' else 'PanelBlueprint'}:state"
        assert cell[key][0] == collapsed, f"{panel}: {cell[key]}"
    assert cell["/time_panel:TimePanelBlueprint:timeline"][0] == "frame"


if __name__ == "__main__":
    sys.exit(main())
