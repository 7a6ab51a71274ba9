#!/usr/bin/env bash
# The README's Foxglove screenshot, made from a real session: `amrd sim`, `amrd view` on its bus,
# Foxglove Studio (index.html) in headless Chromium with docs/foxglove-layout.json, a goal sent
# with amrctl once Studio is connected, a PNG WAIT_S seconds into the drive.
#   docs/foxglove-screenshot/make-screenshot.sh [OUT.png] [WAIT_S]
# Needs: node + npm (`npm install --no-package-lock` here once), Chromium (Debian: apt-get install
# chromium), the repository's venv (PYTHON=... to use another interpreter).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
out=${1:-$repo/docs/foxglove-live-view.png}
wait_s=${2:-25}
py=${PYTHON:-$repo/.venv/bin/python}
[ -d "$here/node_modules/@foxglove/studio-base" ] || (cd "$here" && npm install --no-package-lock --no-audit --no-fund)
port() { "$py" -c 'from amrd.bus import free_tcp_port; print(free_tcp_port())'; }
bus_port=$(port); ws_port=$(port)
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
listening() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }
wait_for() {  # port, what, seconds
  for _ in $(seq "$3"); do listening "$1" && return 0; sleep 1; done
  echo "make-screenshot: $2 is not listening on port $1 after $3 s" >&2; return 1
}
cd "$repo"
"$py" -m amrd sim --listen "tcp/127.0.0.1:$bus_port" --log-level error &
pids+=($!)
wait_for "$bus_port" "amrd sim" 300
"$py" -m amrd view --connect "tcp/127.0.0.1:$bus_port" --port "$ws_port" &
pids+=($!)
wait_for "$ws_port" "amrd view" 60
# the goal is sent once Studio is connected: the picture shows the robot on its way
node "$here/shoot.mjs" --ws "ws://127.0.0.1:$ws_port" --out "$out" --wait-s "$wait_s" \
  --then "'$(dirname "$py")/amrctl' --connect tcp/127.0.0.1:$bus_port goal 3.8 2.8"
