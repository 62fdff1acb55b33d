#!/usr/bin/env bash
# Installs the peer baselines (Open3D 0.19.0, CPU wheel) into .venv-peers, idempotently.
# Debian 12 needs libusb-1.0-0 for `import open3d`.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
venv="$root/.venv-peers"
if ! ldconfig -p | grep -q libusb-1.0.so.0; then
  if command -v apt-get >/dev/null; then
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)
  fi
fi
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
if ! "$venv/bin/python" -c "import open3d, numpy; assert open3d.__version__ == '0.19.0'" 2>/dev/null; then
  "$venv/bin/pip" install -q --disable-pip-version-check "open3d-cpu==0.19.0" "numpy<2.3" "pillow"
fi
"$venv/bin/python" -c "import open3d; print('open3d', open3d.__version__)"
