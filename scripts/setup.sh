#!/usr/bin/env bash
# Install everything cinedub-diffusers and its tests need on a fresh machine (CPU).
# The CPU torch wheel goes in first, so that nothing later pulls a multi-GB CUDA build.
set -euo pipefail
export PIP_ROOT_USER_ACTION=ignore
cd "$(dirname "$0")/.."
# espeak-ng (libespeak-ng) speaks the CineDub-Synth corpus
if ! ldconfig -p 2>/dev/null | grep -q libespeak-ng; then
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq espeak-ng >/dev/null
    else
        echo "warning: libespeak-ng is missing; install espeak-ng (apt-get install espeak-ng) for \`cinedub synth\`" >&2
    fi
fi
python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
python -m pip install --quiet --disable-pip-version-check -e ".[dev,eval,train]"
