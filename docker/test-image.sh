#!/usr/bin/env bash
# Build docker/Dockerfile and run the image without a Docker engine: buildah with chroot
# isolation on a Debian bookworm base made by debootstrap (no image registry needed).
# Checks from outside: /health answers, a mesh uploads, a distance equals the one computed
# outside the container, and data on the volume survives a restart of the container.
#
#   make test-image          (CI=true installs buildah and debootstrap when missing)
#
# Environment: CURRENTS_IMAGE_CACHE (default /var/tmp/currents-image-cache) keeps the
# debootstrap base between runs; DEBIAN_MIRROR (default: debootstrap's own choice).
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
command -v buildah >/dev/null || need+=(buildah)
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
  if [ "${CI:-}" = "true" ] && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "test-image: skipped, ${need[*]} not installed (apt-get install ${need[*]})"
    exit 0
  fi
fi

PY=${PY:-.venv/bin/python}
CACHE=${CURRENTS_IMAGE_CACHE:-/var/tmp/currents-image-cache}
MIRROR=${DEBIAN_MIRROR:-}
export STORAGE_DRIVER=vfs          # overlay needs kernel support a sandbox may lack
export BUILDAH_ISOLATION=chroot    # podman-style runtimes fail here on setrlimit
BASE=localhost/currents-base:bookworm
IMAGE=localhost/currents-service:test
WORK=$(mktemp -d)
SERVER_PID=
CTR=
cleanup() {
  [ -n "$SERVER_PID" ] && kill "$SERVER_PID" 2>/dev/null && wait "$SERVER_PID" 2>/dev/null || true
  [ -n "$CTR" ] && buildah rm "$CTR" >/dev/null 2>&1 || true
  buildah rmi "$IMAGE" >/dev/null 2>&1 || true
  rm -rf "$WORK"
}
trap cleanup EXIT

# ---------------------------------------------------------------- the base image
mkdir -p "$CACHE"
if ! buildah inspect --type image "$BASE" >/dev/null 2>&1; then
  if [ ! -f "$CACHE/bookworm-python.tar" ]; then
    echo "== debootstrap bookworm (python3, venv, pip) into $CACHE"
    t0=$(date +%s)
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
      bookworm "$WORK/rootfs" ${MIRROR:+"$MIRROR"} >"$WORK/debootstrap.log" 2>&1 \
      || { tail -20 "$WORK/debootstrap.log"; exit 1; }
    rm -rf "$WORK/rootfs/var/cache/apt/archives/"*.deb
    tar -C "$WORK/rootfs" -cf "$CACHE/bookworm-python.tar" .
    rm -rf "$WORK/rootfs"
    echo "   debootstrap took $(( $(date +%s) - t0 )) s"
  fi
  echo "== importing the base image"
  ctr=$(buildah from scratch)
  mnt=$(buildah mount "$ctr")
  tar -C "$mnt" -xf "$CACHE/bookworm-python.tar"
  buildah umount "$ctr" >/dev/null
  buildah config --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$ctr"
  buildah commit --quiet "$ctr" "$BASE" >/dev/null
  buildah rm "$ctr" >/dev/null
fi

# ---------------------------------------------------------------- the build
# pip inside the build reaches the index with the host's own CA bundle (pip's `cert`)
CERT=$($PY -m pip config list 2>/dev/null | sed -n "s/^global.cert='\(.*\)'$/\1/p" | head -1)
[ -n "$CERT" ] || CERT=$($PY -m pip config list 2>/dev/null | sed -n "s/^:env:.cert='\(.*\)'$/\1/p" | head -1)
build_args=(--build-arg "BASE_IMAGE=$BASE")
if [ -n "$CERT" ] && [ -f "$CERT" ]; then
  build_args+=(--build-arg "PIP_CERT=$CERT" -v "$CERT:$CERT:ro")
fi
echo "== buildah bud docker/Dockerfile"
t0=$(date +%s)
buildah bud --quiet --layers=false "${build_args[@]}" -f docker/Dockerfile -t "$IMAGE" . >"$WORK/build.log" 2>&1 \
  || { tail -40 "$WORK/build.log"; exit 1; }
BUILD_S=$(( $(date +%s) - t0 ))
SIZE=$(buildah images --format '{{.Size}}' "$IMAGE" | head -1)

# ---------------------------------------------------------------- run it
PORT=$($PY -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
VOLUME="$WORK/volume"
mkdir -p "$VOLUME" && chown 10001 "$VOLUME"
new_container() {
  [ -n "$CTR" ] && buildah rm "$CTR" >/dev/null
  CTR=$(buildah from "$IMAGE")
  # buildah run would put an anonymous volume of its own over the image's VOLUME /data,
  # hiding the bind mount; docker run -v binds it as usual
  buildah config --volume /data- "$CTR"
}
new_container
start_server() {
  buildah run --isolation chroot -v "$VOLUME:/data" "$CTR" -- currents serve --port "$PORT" \
    >"$WORK/server.log" 2>&1 &
  SERVER_PID=$!
  local t0 i
  t0=$($PY -c 'import time; print(time.time())')
  for i in $(seq 1 600); do
    if $PY -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$PORT/health', timeout=2)" 2>/dev/null; then
      HEALTHY_S=$($PY -c "import time; print(round(time.time() - $t0, 2))")
      return 0
    fi
    kill -0 "$SERVER_PID" 2>/dev/null || { cat "$WORK/server.log"; return 1; }
    sleep 0.2
  done
  cat "$WORK/server.log"
  return 1
}
stop_server() {
  kill -INT "$SERVER_PID" 2>/dev/null || true
  wait "$SERVER_PID" 2>/dev/null || true
  SERVER_PID=
}

echo "== first start"
start_server
FIRST_HEALTHY_S=$HEALTHY_S
$PY - "$PORT" "$WORK" <<'PY'
import json, sys, urllib.request
from pathlib import Path

import numpy as np
import trimesh

from service.compute import engine
from service.formats.readers import read_shape

port, work = sys.argv[1], Path(sys.argv[2])
url = f"http://127.0.0.1:{port}"
health = json.load(urllib.request.urlopen(url + "/health"))
print("   /health:", health["device"]["platform"], "/", health["device"]["name"], "/", health["device"]["version"])

s = trimesh.creation.icosphere(subdivisions=3)
x = np.asarray(s.vertices)
files = {"a.ply": trimesh.Trimesh(x, s.faces, process=False).export(file_type="ply"),
         "b.ply": trimesh.Trimesh(x * 1.1 + 0.05 * np.sin(3 * x), s.faces, process=False).export(file_type="ply")}
ids = []
for name, data in files.items():
    (work / name).write_bytes(data)
    boundary = "currentsboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{boundary}--\r\n".encode()
    req = urllib.request.Request(url + "/shapes", data=body, method="POST",
                                 headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    ids.append(json.load(urllib.request.urlopen(req))["id"])
metric = {"lengthscale": 0.3, "precision": "double"}
req = urllib.request.Request(url + "/distances", method="POST", headers={"Content-Type": "application/json"},
                             data=json.dumps({"source": ids[0], "target": ids[1], "metric": metric}).encode())
inside = json.load(urllib.request.urlopen(req))
outside = engine.squared_distance(read_shape(work / "a.ply"), read_shape(work / "b.ply"), metric)
diff = abs(inside["squared_distance"] - outside.squared_distance)
bound = 1e-11 * sum(outside.self_energies)
print(f"   distance check: container d^2 = {inside['squared_distance']!r}, outside d^2 = {outside.squared_distance!r}, "
      f"|diff| = {diff:.3g} (bound {bound:.3g})")
assert diff <= bound, "the container's distance differs from the project's"
(work / "ids.json").write_text(json.dumps({"ids": ids, "d2": inside["squared_distance"]}))
PY
stop_server
OWNER=$(stat -c %u "$VOLUME/currents.sqlite3")
[ "$OWNER" = 10001 ] || { echo "the store was written by uid $OWNER, not the image's non-root user"; exit 1; }
echo "   the store on the volume belongs to uid $OWNER (the image's non-root user)"

echo "== a new container from the image, on the same volume"
new_container
start_server
$PY - "$PORT" "$WORK" <<'PY'
import json, sys, urllib.request
from pathlib import Path

port, work = sys.argv[1], Path(sys.argv[2])
url = f"http://127.0.0.1:{port}"
saved = json.loads((work / "ids.json").read_text())
listed = [s["id"] for s in json.load(urllib.request.urlopen(url + "/shapes"))["shapes"]]
assert listed == saved["ids"], (listed, saved["ids"])
req = urllib.request.Request(url + "/distances", method="POST", headers={"Content-Type": "application/json"},
                             data=json.dumps({"source": saved["ids"][0], "target": saved["ids"][1],
                                              "metric": {"lengthscale": 0.3, "precision": "double"}}).encode())
again = json.load(urllib.request.urlopen(req))["squared_distance"]
assert again == saved["d2"], (again, saved["d2"])
print(f"   after the restart: both shapes still stored, d^2 = {again!r} (same)")
PY
stop_server

echo "== summary"
echo "   image size: $SIZE"
echo "   build time: ${BUILD_S} s"
echo "   start to first healthy /health: ${FIRST_HEALTHY_S} s (restart: ${HEALTHY_S} s)"
echo "test-image: passed"
