#!/usr/bin/env bash
# Installs what edam needs beyond cargo, idempotently. Run by tools/run and .ci/run.
#
#   tools/setup.sh runtime   what running edam needs (tools/run demo):
#       - iproute2 (`ip`): the demo, `edam bench pipeline` and the DDS tests build their own
#         loopback-only network namespace with it.
#       - libonnxruntime.so into .cache/onnxruntime/ (ort loads it at run time, src/depth/onnx.rs),
#         unpacked from the pinned PyPI `onnxruntime` wheel alone (no venv, no dependencies).
#   tools/setup.sh full      (the default) runtime plus the test and training tools (tools/run test,
#       .ci/run): a Python venv at .venv with tools/requirements.txt (pytest, PyTorch for the
#       training package and the ONNX export, onnx, onnxruntime, rosbags, cyclonedds, and mcap with mcap-ros2-support,
#       Foxglove's MCAP reader, for tests/integration/viewers.rs), and
#       Debian's Fast DDS 2.9 (libfastrtps-dev) with g++ for the Fast DDS interop test, which
#       builds its peer (tests/interop/fastdds_peer.cpp) itself and caches it under target/,
#       and nftables for the lossy link of the two-host test (tests/integration/two_hosts.rs).
#
# Each step checks first and does nothing when its result is already in place. With
# ORT_DYLIB_PATH set to an existing libonnxruntime.so, the library step is skipped.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

mode=${1:-full}
case "$mode" in
  runtime|full) ;;
  *) echo "usage: tools/setup.sh [runtime|full]" >&2; exit 2 ;;
esac

# Keep in step with PINNED_ORT_VERSION in src/depth/onnx.rs and tools/requirements.txt.
ort_version=1.31.1

say() { printf 'setup: %s\n' "$*" >&2; }
die() { say "error: $*"; exit 1; }

apt_install() {
  if ! command -v apt-get >/dev/null; then
    die "apt-get not found: install $* by hand"
  fi
  if ! apt-get install -y -q "$@" >/dev/null 2>&1; then
    apt-get update -q >/dev/null || die "apt-get update failed (no network or no root?): install $* by hand"
    apt-get install -y -q "$@" >/dev/null || die "apt-get install $* failed: install it by hand"
  fi
}

# Fails with a clear message when fewer than $1 MiB are free where $2 lives.
need_disk() {
  local need_mib=$1 dir=$2 why=$3 have_kib
  have_kib=$(df --output=avail -k "$dir" | tail -1 | tr -d ' ')
  if [ "$have_kib" -lt $((need_mib * 1024)) ]; then
    die "not enough disk: $((have_kib / 1024)) MiB free under $dir, about $need_mib MiB needed ($why)"
  fi
}

if ! command -v ip >/dev/null; then
  say "installing iproute2"
  apt_install iproute2
fi

# --- full: OpenSSL headers and pkg-config for the `security` feature (RustDDS's DDS Security,
# `edam security`), which the test command builds.
if [ "$mode" = full ] && { [ ! -f /usr/include/openssl/ssl.h ] || ! command -v pkg-config >/dev/null; }; then
  say "installing libssl-dev and pkg-config (for cargo's --features security)"
  apt_install libssl-dev pkg-config
fi

if ! command -v cargo >/dev/null; then
  die "cargo not found: install the Rust toolchain (rustup) first"
fi

# --- full: nftables (`nft`), with which tests/integration/two_hosts.rs makes the link between
# its two network namespaces lossy (2 % of datagrams dropped; netem is not in every kernel).
if [ "$mode" = full ] && ! command -v nft >/dev/null; then
  say "installing nftables (for the lossy-link test)"
  apt_install nftables
fi

# --- full: the Python venv of the test suite and the training tools -------------------------
if [ "$mode" = full ]; then
  # Fast DDS (ROS 2's default DDS) for tests/integration/interop.rs: the headers and libraries
  # only (14 MB download, 176 MB installed with Boost's headers; about 25 s here). The peer's
  # types are written by hand, so neither fastddsgen (a Java tool) nor fastdds-tools is needed.
  if [ ! -f /usr/include/fastdds/dds/domain/DomainParticipant.hpp ] || ! command -v g++ >/dev/null; then
    say "installing libfastrtps-dev and g++ (Fast DDS 2.9, for the Fast DDS interop test)"
    apt_install libfastrtps-dev g++
  fi
  req="$root/tools/requirements.txt"
  venv="$root/.venv"
  command -v python3 >/dev/null || die "python3 not found: the test suite needs Python 3 with venv"
  if [ ! -x "$venv/bin/python" ]; then
    say "creating $venv"
    python3 -m venv "$venv" || die "python3 -m venv failed (Debian: apt-get install python3-venv)"
  fi
  stamp="$venv/.requirements.sha256"
  want=$(sha256sum "$req" | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    # PyPI's Linux torch wheel brings the CUDA libraries: the venv takes about 7 GiB. Say so
    # up front instead of failing halfway with ENOSPC.
    need_disk 9216 "$root" "the test venv: torch with its CUDA libraries"
    say "installing Python packages from tools/requirements.txt (about 7 GiB)"
    # No pip cache: the wheels would take another ~3 GiB and are never reused here.
    "$venv/bin/pip" install -q --no-cache-dir --disable-pip-version-check -r "$req"
    echo "$want" > "$stamp"
  fi
fi

# --- runtime: the ONNX Runtime shared library ------------------------------------------------
ort_dir="$root/.cache/onnxruntime"
ort_lib="$ort_dir/libonnxruntime.so"
if [ -n "${ORT_DYLIB_PATH:-}" ]; then
  # The user's own library: edam takes it first and looks nowhere else (src/depth/onnx.rs).
  [ -f "$ORT_DYLIB_PATH" ] || die "ORT_DYLIB_PATH=$ORT_DYLIB_PATH is not a file"
  say "ONNX Runtime library: $ORT_DYLIB_PATH (ORT_DYLIB_PATH)"
elif [ ! -f "$ort_lib" ]; then
  mkdir -p "$ort_dir"
  venv_lib=""
  if [ -x "$root/.venv/bin/python" ]; then
    venv_lib=$("$root/.venv/bin/python" -c "import onnxruntime, os, glob; d = os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'); print(sorted(glob.glob(os.path.join(d, 'libonnxruntime.so*')))[0])" 2>/dev/null || true)
  fi
  if [ -n "$venv_lib" ] && [ -f "$venv_lib" ]; then
    # The test venv has the same pinned wheel installed: no second download.
    cp "$venv_lib" "$ort_lib.tmp"
    mv "$ort_lib.tmp" "$ort_lib"
    say "ONNX Runtime library: $ort_lib (from $venv_lib)"
  else
    # Only the wheel itself (no numpy, protobuf, ...), then only the one library out of it.
    # pip is just the PyPI client here (it picks the wheel for this platform and Python);
    # edam itself never runs Python.
    py=""
    for p in python3 python; do
      if command -v "$p" >/dev/null && "$p" -m pip --version >/dev/null 2>&1; then py=$p; break; fi
    done
    [ -n "$py" ] || die "no Python with pip to fetch the onnxruntime==$ort_version wheel from PyPI: install python3-pip, or put libonnxruntime.so (onnxruntime $ort_version or any from 1.17) at $ort_lib or in ORT_DYLIB_PATH"
    need_disk 200 "$root" "the onnxruntime wheel and its library"
    tmp=$(mktemp -d "$root/.cache/ort-wheel.XXXXXX")
    trap 'rm -rf "$tmp"' EXIT
    say "downloading onnxruntime==$ort_version (wheel only, about 24 MB) from PyPI"
    "$py" -m pip download -q --no-cache-dir --disable-pip-version-check --no-deps \
      --only-binary=:all: -d "$tmp" "onnxruntime==$ort_version" \
      || die "pip download onnxruntime==$ort_version failed (no network to PyPI, or no wheel for this platform/Python)"
    wheel=$(ls "$tmp"/onnxruntime-*.whl 2>/dev/null | head -1)
    [ -n "$wheel" ] || die "pip download left no onnxruntime wheel in $tmp"
    # A wheel is a zip: Python's zipfile, so no `unzip` is needed.
    "$py" - "$wheel" "$ort_lib.tmp" <<'EOF' || die "no onnxruntime/capi/libonnxruntime.so* in $wheel"
import re, shutil, sys, zipfile
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    names = sorted(n for n in z.namelist()
                   if re.fullmatch(r"onnxruntime/capi/libonnxruntime\.so(\.[0-9.]+)?", n))
    if not names:
        sys.exit(1)
    with z.open(names[-1]) as src, open(dest, "wb") as out:
        shutil.copyfileobj(src, out)
EOF
    chmod 755 "$ort_lib.tmp"
    mv "$ort_lib.tmp" "$ort_lib"
    rm -rf "$tmp"
    trap - EXIT
    say "ONNX Runtime library: $ort_lib (from $(basename "$wheel"))"
  fi
fi
say "ready ($mode)"
