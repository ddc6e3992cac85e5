#!/usr/bin/env bash
# Regenerates the README's pictures of the Rerun review (docs/review-*.png) from the
# sample drive: the whole run at its last frame, and a run that goes wrong (every 4th
# frame, so the sequence stage loses the stop) at a wrong match.
#
#   bash tools/docs_screenshots.sh
#
# Needs what tools/screenshots.sh needs (Xvfb, Mesa lavapipe, rerun-sdk==0.36.3).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q
work=target/docs-screenshots
rm -rf "$work"
mkdir -p "$work" docs
./target/release/camal run pipelines/sample.toml --no-mcap --output "$work/full" --rerun-save "$work/full.rrd" >/dev/null
./target/release/camal run pipelines/sample.toml --no-mcap --every 4 --tolerance 1 --output "$work/every4" \
    --rerun-save "$work/every4.rrd" >/dev/null
bash tools/screenshots.sh "$work/full.rrd" "$work/full-shots" >/dev/null
bash tools/screenshots.sh "$work/every4.rrd" "$work/every4-shots" 20 >/dev/null
cp "$work/full-shots/review.png" docs/review-sample.png
cp "$work/every4-shots/frame-20.png" docs/review-failure.png
echo "wrote docs/review-sample.png docs/review-failure.png"
