#!/usr/bin/env bash
# docker compose, end to end, on a fresh Debian machine where no image registry is reachable:
#   1. the engine: docker.io, docker-compose and debootstrap from Debian packages if missing;
#      dockerd started in the background if none answers;
#   2. a base image without any registry: a Debian bootstrap (this machine's apt mirror) imported
#      with `docker import`, with this machine's CA bundle and pip settings in it;
#   3. the project image (Dockerfile, BASE_IMAGE = that base; --network host for pip);
#   4. `docker compose up -d`: the official router image if it can be pulled, else the router of
#      our own image (docker-compose.router-kinopush.yml);
#   5. two runs through the same long-lived services, `docker compose run --rm supervisor`: the
#      10 kg push, then standing;
#   6. checks the push's recording (box pushed, no fall, every tick) and prints the wall time of
#      this script and the real-time factor through compose;
#   7. `kinopush bench run --connect tcp/router:7447`: the benchmark's figures through compose
#      (both couplings through the services, the bare round trip via the router, in-process in
#      the image), kept in runs/compose-bench.txt.
# Needs root (apt-get, dockerd). Environment:
#   KINOPUSH_BASE_IMAGE  use this base image instead of the bootstrap (e.g. python:3.11-slim)
#   KINOPUSH_KEEP=1      leave the compose services running at the end
set -euo pipefail
cd "$(dirname "$0")/../.."
t0=$SECONDS
log() { echo "[compose $((SECONDS - t0)) s] $*"; }
PROJECT=kinopush-compose-test
BASE=${KINOPUSH_BASE_IMAGE:-kinopush-base:bookworm}

# -- 1. the engine ----------------------------------------------------------------------------
if ! command -v dockerd >/dev/null || ! command -v debootstrap >/dev/null \
   || ! { docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null; }; then
    log "installing docker.io docker-compose debootstrap (Debian packages)"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io docker-compose debootstrap >/dev/null
fi
if ! docker info >/dev/null 2>&1; then
    log "starting dockerd (log: /var/log/kinopush-dockerd.log)"
    nohup dockerd >/var/log/kinopush-dockerd.log 2>&1 &
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
    docker info >/dev/null 2>&1 || { tail -20 /var/log/kinopush-dockerd.log; exit 1; }
fi
if docker compose version >/dev/null 2>&1; then COMPOSE=(docker compose); else COMPOSE=(docker-compose); fi

# -- 2. a base image without a registry -------------------------------------------------------
if ! docker image inspect "$BASE" >/dev/null 2>&1; then
    [ "$BASE" = kinopush-base:bookworm ] || docker pull "$BASE"
fi
if ! docker image inspect "$BASE" >/dev/null 2>&1; then
    # this machine's Debian mirror (deb822 .sources or a classic sources.list line)
    mirror=$(grep -hsoP '^URIs:\s*\K\S+' /etc/apt/sources.list.d/*.sources | grep -v security | head -1 || true)
    [ -n "$mirror" ] || mirror=$(grep -hsoP '^deb\s+(\[[^]]*\]\s+)?\K\S+' /etc/apt/sources.list | head -1 || true)
    mirror=${mirror:-http://deb.debian.org/debian}
    root=$(mktemp -d /var/tmp/kinopush-base.XXXXXX)
    log "debootstrap bookworm from $mirror"
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,gcc,libc6-dev,libegl1,libgl1,ca-certificates \
        bookworm "$root" "$mirror" >/var/log/kinopush-debootstrap.log 2>&1 \
        || { tail -20 /var/log/kinopush-debootstrap.log; exit 1; }
    # pip inside a build reaches the package index with this machine's CA bundle and settings
    cp /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/ca-certificates.crt"
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\ntimeout = %s\n' \
        "$(pip config get global.timeout 2>/dev/null || echo 180)" >"$root/etc/pip.conf"
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" -c . | docker import - "$BASE" >/dev/null
    rm -rf "$root"
    log "base image $BASE imported"
fi

# -- 3. the project image ---------------------------------------------------------------------
log "building kinopush:latest on $BASE"
docker build --network host --build-arg BASE_IMAGE="$BASE" -t kinopush:latest . >/var/log/kinopush-build.log 2>&1 \
    || { tail -30 /var/log/kinopush-build.log; exit 1; }

# -- 4. compose up: the official router image where it can be pulled -------------------------
files=(-f docker-compose.yml)
if docker image inspect eclipse/zenoh:1.10.2 >/dev/null 2>&1 || timeout 60 docker pull -q eclipse/zenoh:1.10.2 >/dev/null 2>&1; then
    log "router: the official eclipse/zenoh:1.10.2 image"
else
    log "router: eclipse/zenoh:1.10.2 cannot be pulled: the router of our own image (docker-compose.router-kinopush.yml)"
    files+=(-f docker-compose.router-kinopush.yml)
fi
dc() { "${COMPOSE[@]}" -p "$PROJECT" "${files[@]}" "$@"; }
cleanup() { [ "${KINOPUSH_KEEP:-0}" = 1 ] || dc down -t 5 >/dev/null 2>&1 || true; }
trap cleanup EXIT
mkdir -p runs
dc up -d --no-build
log "services up"

# -- 5. runs through the same long-lived services --------------------------------------------
t_push=$SECONDS
KINOPUSH_SCENARIO=scenarios/push_10kg.toml dc run -T --rm supervisor | tee runs/compose-push_10kg.txt
t_push=$((SECONDS - t_push))
# each run gets a unique id (push_10kg-YYYYmmdd-HHMMSS): its directory, as the supervisor printed it
push_dir=$(grep -oP '^run directory: \K\S+' runs/compose-push_10kg.txt | tail -1)
[ -n "$push_dir" ] && [ -f "$push_dir/summary.json" ] || { echo "no run directory of the push"; exit 1; }
dc run -T --rm supervisor supervise scenarios/stand.toml --connect tcp/router:7447 --out runs --duration 2 \
    | tee runs/compose-stand.txt

# -- 6. the outcome, from the recording -------------------------------------------------------
docker run --rm -i --entrypoint python3 -v "$PWD/runs:/opt/kinopush/runs" kinopush:latest - "$push_dir" <<'EOF'
import json
import os
import sys

import numpy as np

from kinopush.recording import read_recording
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

run = sys.argv[1]
run_id = os.path.basename(run.rstrip("/"))  # the run id is the directory's name
rec = read_recording(run)
states = sorted({s.tick: s for s in rec[f"kinopush/{run_id}/plant/state"]}.values(), key=lambda s: s.tick)
a = trajectory_arrays(states)
summary = json.load(open(run + "/summary.json"))
dx = float(a["p_WO"][-1, 0] - a["p_WO"][0, 0])
tilt = float(np.degrees(np.abs(a["rpy_WB"][:, :2]).max()))
print(f"{run_id} through compose: {len(states) - 1} ticks, box pushed {dx:.3f} m, roll/pitch <= {tilt:.1f} deg, "
      f"error {summary.get('error')}, verdict ok {summary.get('ok')}, dropped {summary.get('dropped')}, "
      f"real-time factor {summary['real_time_factor']:.2f}x")
# lockstep is deterministic: the same trajectory as the in-process runner, bit for bit
ip = run_inprocess(load_scenario(run + "/scenario.toml"))
b = trajectory_arrays(ip.states)
same = all(np.array_equal(a[k], b[k]) for k in ("p_WB", "rpy_WB", "v_WB_W", "q", "tau", "p_WO", "yaw_WO", "v_WO_W"))
print(f"equal to the in-process run bit for bit: {same}; in-process real-time factor {ip.rtf:.2f}x "
      f"(same image, just after): compose / in-process = {summary['real_time_factor'] / ip.rtf:.2f}")
ok = (summary.get("error") is None and summary.get("ok") is True and rec.complete and rec.unreadable == 0
      and len(states) - 1 == summary["ticks"] == 13000 and dx > 1.5 and tilt < 15 and not summary["fell"] and same)
sys.exit(0 if ok else 1)
EOF
grep -q "real-time factor" runs/compose-stand.txt

# -- 7. the benchmark's figures through compose ----------------------------------------------
# kinopush bench run through the same services (both couplings, via the router), the bare round
# trip between two clients of the router, and the in-process runner in the same image
log "kinopush bench run through compose"
dc run -T --rm supervisor bench run --connect tcp/router:7447 --scenario scenarios/push_10kg.toml \
    --duration 6 --round-trips 2000 | tee runs/compose-bench.txt
grep -q "multi-process lockstep jacobi" runs/compose-bench.txt
log "PASSED: wall time $((SECONDS - t0)) s (the push run: $t_push s)"
