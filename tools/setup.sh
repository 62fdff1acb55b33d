#!/usr/bin/env bash
# Installs everything edam needs beyond cargo, idempotently. Run by tools/run and .ci/run.
#   - iproute2 (`ip`): the DDS tests build their own loopback-only network namespace with it.
#   - a Python venv at .venv with tools/requirements.txt (test-time Python tools, PyTorch for the
#     training package and the ONNX export, the onnxruntime wheel).
#   - libonnxruntime.so from that wheel into .cache/onnxruntime/ (ort loads it at run time).
# Each step checks first and does nothing when its result is already in place.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

say() { printf 'setup: %s\n' "$*" >&2; }

apt_install() {
  if ! command -v apt-get >/dev/null; then
    say "apt-get not found: install $* by hand"; return 1
  fi
  if ! apt-get install -y -q "$@" >/dev/null 2>&1; then
    apt-get update -q >/dev/null
    apt-get install -y -q "$@" >/dev/null
  fi
}

if ! command -v ip >/dev/null; then
  say "installing iproute2"
  apt_install iproute2
fi

if ! command -v cargo >/dev/null; then
  say "cargo not found: install the Rust toolchain (rustup) first"; exit 1
fi

# Python tools, only when the requirements list names any.
req="$root/tools/requirements.txt"
if grep -qvE '^\s*(#|$)' "$req" 2>/dev/null; then
  venv="$root/.venv"
  if [ ! -x "$venv/bin/python" ]; then
    say "creating $venv"
    python3 -m venv "$venv"
  fi
  stamp="$venv/.requirements.sha256"
  want=$(sha256sum "$req" | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    # PyPI's Linux torch wheel brings the CUDA libraries: the venv takes about 7 GiB. Say so
    # up front instead of failing halfway with ENOSPC.
    need_kib=$((9 * 1024 * 1024))
    have_kib=$(df --output=avail -k "$venv" | tail -1 | tr -d ' ')
    if [ "$have_kib" -lt "$need_kib" ]; then
      say "not enough disk for the Python packages: $((have_kib / 1024)) MiB free under $venv, about 9216 MiB needed (torch with its CUDA libraries)"
      exit 1
    fi
    say "installing Python packages from tools/requirements.txt"
    # No pip cache: the wheels would take another ~3 GiB and are never reused here.
    "$venv/bin/pip" install -q --no-cache-dir --disable-pip-version-check -r "$req"
    echo "$want" > "$stamp"
  fi
fi
# The ONNX Runtime shared library for `ort` (load-dynamic), from the pinned PyPI wheel in the
# venv, into the project cache where edam looks for it (src/depth/onnx.rs).
ort_dir="$root/.cache/onnxruntime"
if [ ! -f "$ort_dir/libonnxruntime.so" ]; then
  lib=$("$root/.venv/bin/python" -c "import onnxruntime, os, glob; d = os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'); print(sorted(glob.glob(os.path.join(d, 'libonnxruntime.so*')))[0])")
  mkdir -p "$ort_dir"
  cp "$lib" "$ort_dir/libonnxruntime.so.tmp" && mv "$ort_dir/libonnxruntime.so.tmp" "$ort_dir/libonnxruntime.so"
  say "ONNX Runtime library: $ort_dir/libonnxruntime.so (from $lib)"
fi
say "ready"
