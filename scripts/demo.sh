#!/usr/bin/env bash
# Set up, convert the bundled tiny official checkpoint into a diffusers folder, run one transformer forward.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
FIXTURES="${CINEDUB_FIXTURES:-../shared/fixtures/official_tiny}"
cinedub convert \
    --checkpoint "$FIXTURES/official_tiny.ckpt" \
    --model-config "$FIXTURES/model_config.json" \
    --text-encoder "$FIXTURES/weights/google/t5gemma-ml-ml-ul2" \
    --audio-text-encoder "$FIXTURES/weights/google/flan-t5-base" \
    --output demo-output/cinedub-tiny --overwrite
python examples/tiny_forward.py demo-output/cinedub-tiny --fixtures "$FIXTURES"
