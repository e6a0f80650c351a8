#!/usr/bin/env bash
# Set up, make a short talking-character clip, dub it with the tiny random pipeline, then convert the bundled tiny
# official checkpoint and check one transformer forward against the official output.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
FIXTURES=tests/fixtures/official_tiny

cinedub synth --out demo-output/synth --clips 1 --seed 0 --duration 4 --speakers 2 --no-sfx --overwrite
TRANSCRIPT=$(python -c "import json; print(json.loads(open('demo-output/synth/manifest.jsonl').readline())['trans_cap'])")
cinedub dub demo-output/synth/synth_00000/clip.mp4 --transcript "$TRANSCRIPT" --model tiny-random --steps 10 \
    --out demo-output/dubbed --overwrite
echo "(tiny-random has random weights, so the dubbed audio is noise; see README for the released model)"

cinedub convert \
    --checkpoint "$FIXTURES/official_tiny.ckpt" \
    --model-config "$FIXTURES/model_config.json" \
    --text-encoder "$FIXTURES/weights/google/t5gemma-ml-ml-ul2" \
    --audio-text-encoder "$FIXTURES/weights/google/flan-t5-base" \
    --output demo-output/cinedub-tiny --overwrite
python examples/tiny_forward.py demo-output/cinedub-tiny --fixtures "$FIXTURES"
