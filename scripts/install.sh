#!/usr/bin/env bash
# Installs curate with every extra (`.[all]`: model, cluster, video, egodex, report; see pyproject.toml)
# into .venv (torch 2.13.0 CPU first, so no CUDA build is pulled).
#   scripts/install.sh           the package
#   scripts/install.sh --test    + test dependencies (moto's S3 server for tests/s3), Debian's ffmpeg and chromium, and the
#                                separate lerobot 0.4.4 reader environment (.venv-lerobot)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
want_test=0
[ "${1:-}" = "--test" ] && want_test=1

pip_q() { "$@" -q --disable-pip-version-check 2>&1 | grep -v "is ignored: it is neither" || true; }

if [ ! -x .venv/bin/python ]; then "$PY" -m venv .venv; fi
pip_q .venv/bin/python -m pip install "torch==2.13.0"
if [ $want_test = 1 ]; then
  pip_q .venv/bin/python -m pip install -e ".[all,test]"  # test: moto[server], boto3 (tests/s3)
else
  pip_q .venv/bin/python -m pip install -e ".[all]"
fi
.venv/bin/python -c "import curate, torch; print('curate', curate.__version__, 'torch', torch.__version__)"

if [ $want_test = 1 ]; then
  if ! command -v ffmpeg >/dev/null || ! command -v chromium >/dev/null; then
    if [ "$(id -u)" = 0 ]; then
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg chromium >/dev/null
    else
      echo "warning: ffmpeg/chromium missing and not root: tests that need them will skip" >&2
    fi
  fi
  # lerobot 0.4.4 pins torch<2.11 and older hub/datasets/av: it lives in its own environment,
  # installed --no-deps with its real dependencies, and is used only to read our outputs.
  if [ ! -x .venv-lerobot/bin/python ] || ! .venv-lerobot/bin/python -c "import lerobot" 2>/dev/null; then
    "$PY" -m venv .venv-lerobot
    pip_q .venv-lerobot/bin/python -m pip install "torch==2.14.1" "torchvision==0.29.1"
    pip_q .venv-lerobot/bin/python -m pip install --no-deps "lerobot==0.4.4"
    pip_q .venv-lerobot/bin/python -m pip install "datasets<5" "huggingface-hub<0.36" "av<16" accelerate einops \
      "draccus==0.10.0" "deepdiff<9" jsonlines termcolor "imageio[ffmpeg]" torchcodec pyarrow pandas \
      numpy packaging pyyaml gymnasium opencv-python-headless pyserial diffusers
  fi
  # lerobot-train imports pyserial (motors) and diffusers (groot) at start: the "after curate" path
  .venv-lerobot/bin/python -c "import serial, diffusers" 2>/dev/null \
    || pip_q .venv-lerobot/bin/python -m pip install pyserial diffusers "huggingface-hub<0.36"
  .venv-lerobot/bin/python -c "import lerobot; print('lerobot', lerobot.__version__)" 2>/dev/null \
    || echo "warning: the lerobot reader environment did not install" >&2
fi
