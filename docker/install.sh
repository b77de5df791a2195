#!/bin/sh
# Install a trackqa release into a new venv exactly as locked: the runtime dependencies from
# requirements.txt (exported from uv.lock, every file's hash checked), then the wheel itself
# without resolving anything. The image runs this, and so does the packaging test.
#   docker/install.sh VENV REQUIREMENTS_TXT WHEEL
set -eu
VENV="$1"
REQUIREMENTS="$2"
WHEEL="$3"
PYTHON="${PYTHON:-python3}"

"$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install --quiet --no-cache-dir --require-hashes --no-deps -r "$REQUIREMENTS"
"$VENV/bin/pip" install --quiet --no-cache-dir --no-deps "$WHEEL"
# Every requirement of the wheel is met by what the lock installed.
"$VENV/bin/pip" check
