#!/usr/bin/env bash
# Install everything cinedub-diffusers and its tests need on a fresh machine (CPU).
# The CPU torch wheel goes in first, so that nothing later pulls a multi-GB CUDA build.
set -euo pipefail
export PIP_ROOT_USER_ACTION=ignore
cd "$(dirname "$0")/.."
# Debian packages: espeak-ng (libespeak-ng) speaks the CineDub-Synth corpus; headless Chromium and its driver run the
# web app's browser test (tests/test_app.py)
missing=()
ldconfig -p 2>/dev/null | grep -q libespeak-ng || missing+=(espeak-ng)
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
if [ "${#missing[@]}" -gt 0 ]; then
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "warning: missing ${missing[*]}: apt-get install ${missing[*]} (\`cinedub synth\`, the browser test)" >&2
    fi
fi
python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
python -m pip install --quiet --disable-pip-version-check -e ".[dev,eval,train,app]"
