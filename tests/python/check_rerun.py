"""Opens a recording camal wrote with the official rerun-sdk (0.36.3) and checks that
every entity camal promises is there, with one row per query frame where it should be.
Run by tests/rerun.rs when CAMAL_PYTHON names a venv's python with rerun-sdk."""

import argparse
import sys

import rerun as rr

# Exit status meaning "cannot check here" (the Rust test then skips with this script's
# message), as opposed to a failed check.
CANNOT_CHECK = 77


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--queries", type=int, required=True)
    ap.add_argument("--layers", nargs="+", required=True)
    args = ap.parse_args()

    try:
        import datafusion  # noqa: F401  (rr.server's dataset reader needs it)
    except ImportError:
        print("rerun-sdk's reader needs the [datafusion] extra: pip install 'rerun-sdk[datafusion]==0.36.3'")
        return CANNOT_CHECK

    with rr.server.Server(host="127.0.0.1", datasets={"camal": [args.path]}) as server:
        ds = server.client().get_dataset("camal")
        table = ds.reader(index="frame").to_arrow_table()
        static = ds.reader(index=None).to_arrow_table()

    def rows(tbl, entity):
        cols = [c for c in tbl.column_names if c.split(":")[0] == "/" + entity]
        assert cols, f"no columns for /{entity}; have {sorted(set(c.split(':')[0] for c in tbl.column_names))}"
        # Rows where any of the entity's components is set.
        n = 0
        for i in range(tbl.num_rows):
            if any(tbl.column(c)[i].is_valid for c in cols):
                n += 1
        return n

    per_frame = ["query/image", "match/reference/image", "match/score", "match/runner_up",
                 "match/correct", "match/reference_index"]
    per_frame += [f"query/attention/{l}" for l in args.layers]
    per_frame += [f"query/attention/{l}/boxes" for l in args.layers]
    per_frame += [f"timing/{s}" for s in ["decode", "cnn", "regions", "vlad", "match", "sequence", "queued"]]
    counts = {}
    for e in per_frame:
        counts[e] = rows(table, e)
        assert counts[e] == args.queries, f"/{e}: {counts[e]} rows, expected {args.queries}"
    for e in ["eval/pr_curve", "eval/summary"]:
        assert rows(static, e) >= 1, f"/{e} missing"
    # The score matrix grows with the drive: several snapshots, with the path and truth.
    for e in ["eval/similarity", "eval/similarity/path", "eval/similarity/truth"]:
        assert rows(table, e) >= 2, f"/{e}: {rows(table, e)} snapshots"
    assert "frame" in table.column_names and "log_time" in table.column_names, table.column_names
    print(f"ok: {len(per_frame)} per-frame entities x {args.queries} rows, eval/* present")


if __name__ == "__main__":
    sys.exit(main())
