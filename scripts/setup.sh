#!/usr/bin/env bash
# Install everything cinedub-diffusers and its tests need on a fresh machine (CPU).
# The CPU torch wheel goes in first, so that nothing later pulls a multi-GB CUDA build.
set -euo pipefail
export PIP_ROOT_USER_ACTION=ignore
cd "$(dirname "$0")/.."
python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
python -m pip install --quiet --disable-pip-version-check -e ".[dev]"
