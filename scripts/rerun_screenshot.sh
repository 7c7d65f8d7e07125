#!/usr/bin/env bash
# Regenerate docs/img/rerun-live.png: the live Rerun view of a tracking run on the twin.
#
#   scripts/rerun_screenshot.sh [OUT.png]        (default docs/img/rerun-live.png)
#
# 1. records an ARC tracking run on the twin (Table 3.1's 2.4 um 100 Hz sine at 50 kHz) through
#    the telemetry publisher's Rerun sink into an .rrd (scripts/record_track_rrd.py);
# 2. opens it in the native Rerun viewer on a virtual X screen (Xvfb), rendered in software by
#    Mesa's Vulkan driver (lavapipe), and lets the viewer take its own screenshot once the
#    recording has loaded (rerun --screenshot-to);
# 3. scales the shot (the viewer renders it at 2x) to WIDTHxHEIGHT and stores it as a
#    palette PNG (Pillow, which matplotlib already brings).
#
# Needs: Xvfb and a Vulkan driver (Debian: xvfb mesa-vulkan-drivers), the project's Python
# environment (scripts/_venv.sh; or set VENV_PYTHON to an interpreter with the dependencies).
# Environment: RRD=FILE shows an existing recording instead of recording one; CASE=table31|10um;
# WIDTH/HEIGHT (logical points, default 1600x1000); TIMEOUT_S for the viewer (default 240).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

out=${1:-docs/img/rerun-live.png}
width=${WIDTH:-1600}
height=${HEIGHT:-1000}
case_=${CASE:-table31}
if [ -n "${VENV_PYTHON:-}" ]; then
    py=$VENV_PYTHON
else
    source scripts/_venv.sh
    py=.venv/bin/python
fi
command -v Xvfb >/dev/null || { echo "rerun_screenshot: Xvfb not found (Debian: apt-get install xvfb)" >&2; exit 2; }

tmp=$(mktemp -d)
xvfb_pid=
cleanup() {
    [ -n "$xvfb_pid" ] && kill "$xvfb_pid" 2>/dev/null || true
    rm -rf "$tmp"
}
trap cleanup EXIT
start=$(date +%s)

rrd=${RRD:-}
if [ -z "$rrd" ]; then
    rrd=$tmp/run.rrd
    "$py" scripts/record_track_rrd.py "$rrd" --case "$case_"
fi

# The virtual screen is twice the window, so the X pointer (at the screen's centre) lies
# outside the viewer's window and no hover tooltip or highlight ends up in the picture.
Xvfb -displayfd 3 -screen 0 "$((2 * width + 16))x$((2 * height + 16))x24" -nolisten tcp \
    3>"$tmp/display" 2>"$tmp/xvfb.log" &
xvfb_pid=$!
for _ in $(seq 50); do [ -s "$tmp/display" ] && break; sleep 0.1; done
[ -s "$tmp/display" ] || { echo "rerun_screenshot: Xvfb did not start:" >&2; cat "$tmp/xvfb.log" >&2; exit 1; }

export DISPLAY=:$(head -1 "$tmp/display")
export CI=1                                  # no analytics
export XDG_RUNTIME_DIR=$tmp                  # winit wants one
lvp=$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -1 || true)
[ -n "$lvp" ] && export VK_ICD_FILENAMES=$lvp   # Mesa's software Vulkan (lavapipe)

# --port auto: a new viewer on a free port (with the default 9876, a viewer already running there
# would be handed the file instead).
timeout "${TIMEOUT_S:-240}" "$py" -m rerun --renderer vulkan --bind 127.0.0.1 --port auto \
    --hide-welcome-screen --window-size "${width}x${height}" \
    --screenshot-to "$tmp/shot.png" "$rrd" >"$tmp/viewer.log" 2>&1 || {
    echo "rerun_screenshot: the viewer failed or timed out; its log:" >&2
    tail -20 "$tmp/viewer.log" >&2
    exit 1
}
[ -s "$tmp/shot.png" ] || { echo "rerun_screenshot: no screenshot written" >&2; tail -20 "$tmp/viewer.log" >&2; exit 1; }

mkdir -p "$(dirname "$out")"
"$py" - "$tmp/shot.png" "$out" "$width" "$height" <<'EOF'
import sys
from PIL import Image
src, dst, w, h = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
im = Image.open(src).convert("RGB")
if im.size != (w, h):
    im = im.resize((w, h), Image.LANCZOS)
im.quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(dst, optimize=True)
EOF
echo "$out: $(stat -c %s "$out") bytes, $(( $(date +%s) - start )) s"
