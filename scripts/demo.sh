#!/usr/bin/env bash
# Set up; make a held-out CineDub-Synth clip (two speakers and sounding props; its sentences are from the test split,
# never heard in training); dub it with the bundled synth-tiny model from its transcript, sound prompt and reference
# voices; score the dub against the clip's truth. Then convert the bundled tiny official checkpoint and check one
# transformer forward against the official output.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
FIXTURES=tests/fixtures/official_tiny
OUT=demo-output

cinedub synth --out "$OUT/synth" --clips 1 --seed 2027 --duration 7-9 --speakers 2 --tasks v2sa --test-fraction 1 \
    --version 2 --overwrite  # the corpus version synth-tiny was trained on
ROW="$OUT/synth/manifest.jsonl"
field() { python -c "import json, sys; r = json.loads(open('$ROW').readline()); print($1)"; }
cinedub dub "$OUT/synth/synth_00000/clip.mp4" --model synth-tiny --steps 50 \
    --transcript "$(field "r['trans_cap']")" \
    --sound-prompt "$(field "r['text_prompt']")" \
    --reference-audio "$(field "','.join('$OUT/synth/' + s['ref_wav'] for s in r['speakers'])")" \
    --out "$OUT/dubbed" --overwrite
mkdir -p "$OUT/scored"
cp "$OUT/dubbed/clip.wav" "$OUT/scored/synth_00000.wav"
cinedub evaluate --generated "$OUT/scored" --manifest "$ROW" --metrics onset,sync,wer \
    --asr pocketsphinx:cinedub-synth --plot "$OUT/scored/report.png"
echo "dubbed: $OUT/dubbed/clip.wav and $OUT/dubbed/clip.dubbed.mp4 (figures above: onset_f1, speech_iou_words, wer)"

cinedub convert \
    --checkpoint "$FIXTURES/official_tiny.ckpt" \
    --model-config "$FIXTURES/model_config.json" \
    --text-encoder "$FIXTURES/weights/google/t5gemma-ml-ml-ul2" \
    --audio-text-encoder "$FIXTURES/weights/google/flan-t5-base" \
    --output "$OUT/cinedub-tiny" --overwrite
python examples/tiny_forward.py "$OUT/cinedub-tiny" --fixtures "$FIXTURES"
