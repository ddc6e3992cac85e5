#!/usr/bin/env bash
# Headless screenshots of the Rerun viewer (0.36.x) showing a recording.
#
#   bash tools/screenshots.sh RECORDING.rrd OUT_DIR [FRAME ...]
#
# Writes OUT_DIR/review.png (time cursor on the last frame) and, per FRAME,
# OUT_DIR/frame-<N>.png (time cursor on that frame of the timeline), 1600x1000.
#
# How: starts Xvfb on a free display (-displayfd), runs the native viewer on a
# snapshot of the recording in a 1600x1000 window (software Vulkan: Mesa
# lavapipe), then tools/screenshots.py drives the viewer through
# `rerun viewer-mcp` (the viewer's own control API): waits until the recording
# is loaded, sets the time cursor exactly (this pauses playback), and captures
# until two consecutive screenshots are identical and not blank.
# Viewer and Xvfb are killed on exit, also on error or Ctrl-C.
#
# Environment (all optional):
#   RERUN=/path/to/rerun        viewer executable (default: /tmp/civenv/bin/rerun, else `rerun` on PATH)
#   PYTHON=/path/to/python      python with pillow+psutil (default: the python next to RERUN)
#   TIMELINE=frame              timeline the FRAME numbers refer to
#   SCREENSHOTS_HEADLESS=1      no Xvfb: use the viewer's own `--headless` mode instead
#   SCREENSHOTS_RUST_LOG=error  viewer log level (warn/info also pop up as toasts in the pictures)
#   LOAD_TIMEOUT=120 SETTLE_TIMEOUT=30   seconds
#   SCREENSHOTS_PORT=N          viewer gRPC port for the first try (default: a free one)
#   KEEP_WORK=1                 keep the temp dir with the logs
set -euo pipefail

die() { echo "screenshots.sh: ERROR: $*" >&2; exit 1; }

if [[ $# -lt 2 || "$1" == -h || "$1" == --help ]]; then
    sed -n '2,25p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi

RRD=$1
OUT_DIR=$2
shift 2
FRAMES=("$@")
for f in "${FRAMES[@]}"; do
    [[ "$f" =~ ^-?[0-9]+$ ]] || die "FRAME must be an integer, got '$f'"
done
[[ -f "$RRD" && -r "$RRD" ]] || die "recording '$RRD' does not exist or is not readable"

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
TIMELINE=${TIMELINE:-frame}
HEADLESS=${SCREENSHOTS_HEADLESS:-0}
WIDTH=1600
HEIGHT=1000

# ---------------------------------------------------------------- dependencies
if [[ -z "${RERUN:-}" ]]; then
    if [[ -x /tmp/civenv/bin/rerun ]]; then RERUN=/tmp/civenv/bin/rerun
    else RERUN=$(command -v rerun || true); fi
fi
[[ -n "$RERUN" && -x "$RERUN" ]] || die "no rerun viewer found; create it with:
  python3 -m venv /tmp/civenv && /tmp/civenv/bin/pip install 'rerun-sdk[datafusion]==0.36.3'
(or set RERUN=/path/to/rerun)"
RERUN_VERSION=$("$RERUN" --version 2>/dev/null | head -n1 || true)
[[ "$RERUN_VERSION" == *" 0.36."* ]] || \
    echo "screenshots.sh: WARNING: expected rerun 0.36.x, got '$RERUN_VERSION' (pip install 'rerun-sdk==0.36.3')" >&2
PYTHON=${PYTHON:-$(dirname "$RERUN")/python}
[[ -x "$PYTHON" ]] || PYTHON=$(command -v python3 || true)
[[ -n "$PYTHON" ]] || die "python3 not found (apt-get install -y python3)"
"$PYTHON" -c 'import PIL, psutil' 2>/dev/null || \
    die "$PYTHON lacks pillow/psutil: $PYTHON -m pip install pillow psutil (both come with rerun-sdk)"
"$RERUN" viewer-mcp --help >/dev/null 2>&1 || die "'$RERUN viewer-mcp' is unavailable (needs rerun-sdk 0.36.x)"

LVP_ICD=$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -n1 || true)
[[ -n "$LVP_ICD" ]] || die "Mesa lavapipe Vulkan driver missing: apt-get install -y mesa-vulkan-drivers"
# (no `grep -q`: with pipefail, an early exit of grep makes the pipeline fail)
{ /sbin/ldconfig -p 2>/dev/null || ldconfig -p 2>/dev/null || true; } | grep 'libvulkan\.so\.1' >/dev/null || \
    die "Vulkan loader missing: apt-get install -y libvulkan1"
if [[ "$HEADLESS" != 1 ]]; then
    command -v Xvfb >/dev/null || die "Xvfb missing: apt-get install -y xvfb  (or run with SCREENSHOTS_HEADLESS=1)"
    command -v import >/dev/null || \
        echo "screenshots.sh: note: ImageMagick 'import' missing (only a fallback): apt-get install -y imagemagick" >&2
fi

mkdir -p "$OUT_DIR" || die "cannot create OUT_DIR '$OUT_DIR'"

# ---------------------------------------------------------------- cleanup
WORK=$(mktemp -d "${TMPDIR:-/tmp}/camal-shots.XXXXXX")
XVFB_PID=
VIEWER_PID=
HELPER_PID=
STATUS=1
pick_port() {
    "$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
stop_viewer() {
    [[ -n "$VIEWER_PID" ]] || return 0
    # The viewer runs in its own session/process group (setsid): the python
    # `rerun` shim and the native viewer it spawns go down together.
    kill -TERM -- "-$VIEWER_PID" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$VIEWER_PID" 2>/dev/null || break; sleep 0.1; done
    kill -KILL -- "-$VIEWER_PID" 2>/dev/null || true
    wait "$VIEWER_PID" 2>/dev/null || true
    VIEWER_PID=
}

cleanup() {
    set +e
    if [[ -n "$HELPER_PID" ]]; then
        kill -TERM "$HELPER_PID" 2>/dev/null
        wait "$HELPER_PID" 2>/dev/null
    fi
    stop_viewer
    if [[ -n "$XVFB_PID" ]]; then
        kill -TERM "$XVFB_PID" 2>/dev/null
        for _ in $(seq 30); do kill -0 "$XVFB_PID" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$XVFB_PID" 2>/dev/null
        wait "$XVFB_PID" 2>/dev/null
    fi
    if [[ "$STATUS" != 0 ]]; then
        for l in xvfb.log viewer.log mcp.log; do
            [[ -s "$WORK/$l" ]] && { echo "---- last lines of $l:" >&2; tail -n 15 "$WORK/$l" >&2; }
        done
    fi
    if [[ "${KEEP_WORK:-0}" == 1 ]]; then echo "screenshots.sh: kept $WORK" >&2; else rm -rf "$WORK"; fi
}
trap cleanup EXIT
trap 'echo "screenshots.sh: interrupted" >&2; exit 130' INT
trap 'echo "screenshots.sh: terminated" >&2; exit 143' TERM HUP

# Snapshot the recording so that it cannot change under the viewer.
REC="$WORK/$(basename "$RRD")"
cp "$RRD" "$REC"
mkdir -m 700 "$WORK/xdg"

# ---------------------------------------------------------------- Xvfb
VIEWER_ARGS=()
DISPLAY_ARG=()
if [[ "$HEADLESS" == 1 ]]; then
    unset DISPLAY
    VIEWER_ARGS+=(--headless)
else
    # -displayfd: the X server picks a free display number and writes it to fd 3.
    # Composite must be off, or captures come out black.
    Xvfb -displayfd 3 -screen 0 "${WIDTH}x${HEIGHT}x24" -extension Composite -nolisten tcp -noreset \
        3>"$WORK/display" >"$WORK/xvfb.log" 2>&1 &
    XVFB_PID=$!
    for _ in $(seq 100); do
        [[ -s "$WORK/display" ]] && break
        kill -0 "$XVFB_PID" 2>/dev/null || die "Xvfb failed to start"
        sleep 0.1
    done
    [[ -s "$WORK/display" ]] || die "Xvfb did not report a display within 10s"
    export DISPLAY=":$(tr -dc 0-9 <"$WORK/display")"
    DISPLAY_ARG=(--display "$DISPLAY")
    echo "screenshots.sh: Xvfb on $DISPLAY" >&2
    # The X pointer starts in the middle of the screen, where it would hover a
    # view (highlighting it and its blueprint entry). Park it on the empty
    # middle of the viewer's top bar instead.
    if command -v xdotool >/dev/null; then
        xdotool mousemove "$((WIDTH / 2))" 12 || true
    else
        echo "screenshots.sh: note: xdotool missing (apt-get install -y xdotool); the mouse pointer will hover the middle of the screen" >&2
    fi
fi

# ---------------------------------------------------------------- viewer
export WGPU_BACKEND=vulkan
export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-$LVP_ICD}
export XDG_RUNTIME_DIR="$WORK/xdg"
export RUST_LOG=${SCREENSHOTS_RUST_LOG:-error}
# A fresh free port per attempt (the default 9876 may belong to another viewer,
# which would be handed the file; and parallel runs would race for `--port auto`).
# screenshots.py exits 3 when the viewer did not get its port: try another one.
for attempt in 1 2 3; do
    if [[ $attempt == 1 && -n "${SCREENSHOTS_PORT:-}" ]]; then PORT=$SCREENSHOTS_PORT; else PORT=$(pick_port); fi
    setsid "$RERUN" "$REC" --window-size "${WIDTH}x${HEIGHT}" --port "$PORT" --bind 127.0.0.1 \
        "${VIEWER_ARGS[@]}" </dev/null >"$WORK/viewer.log" 2>&1 &
    VIEWER_PID=$!
    "$PYTHON" "$HERE/screenshots.py" --viewer-pid "$VIEWER_PID" --port "$PORT" --rerun "$RERUN" \
        --out-dir "$OUT_DIR" --timeline "$TIMELINE" --width "$WIDTH" --height "$HEIGHT" "${DISPLAY_ARG[@]}" \
        --mcp-log "$WORK/mcp.log" --viewer-log "$WORK/viewer.log" --load-timeout "${LOAD_TIMEOUT:-120}" --settle-timeout "${SETTLE_TIMEOUT:-30}" \
        -- "${FRAMES[@]}" &
    HELPER_PID=$!
    # `wait` (unlike a foreground command) lets the INT/TERM traps run at once.
    rc=0
    wait "$HELPER_PID" || rc=$?
    HELPER_PID=
    [[ $rc == 3 && $attempt -lt 3 ]] || break
    echo "screenshots.sh: viewer did not get port $PORT, retrying" >&2
    stop_viewer
done
[[ $rc == 0 ]] || die "taking the screenshots failed"
STATUS=0
