"""The parts synth-tiny is built from: the BPE transcript tokenizer and the pipeline's saved Synchformer framing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.synthetic import SynthOptions
from cinedub_diffusers.synthetic.corpus import generate_clip
from cinedub_diffusers.synthetic.tokenizer import train_synth_tokenizer
from cinedub_diffusers.testing import make_test_video


@pytest.fixture(scope="module")
def three_speaker_row(tmp_path_factory):
    """A 10 s CineDub-Synth clip of three speakers (seed 5, clip 0 draws five turns)."""
    options = SynthOptions(speakers=(3, 3), duration=(10.0, 10.0), tasks=("v2s",), size=(64, 64), cuts=False)
    return generate_clip(0, 5, options, tmp_path_factory.mktemp("three"))


def test_bpe_holds_a_whole_three_speaker_transcript(three_speaker_row, tmp_path):
    from transformers import AutoTokenizer

    transcript = three_speaker_row["trans_cap"]
    assert len(three_speaker_row["segments"]) >= 4 and len(transcript.encode()) + 1 > 196  # bytes would be cut
    tokenizer = train_synth_tokenizer([])  # the grammar and descriptions alone
    ids = tokenizer(transcript).input_ids
    assert len(ids) <= 196 and ids[-1] == tokenizer.eos_token_id
    assert tokenizer.unk_token_id not in ids
    tokens = tokenizer.convert_ids_to_tokens(ids)
    assert tokens.count("<S>") == tokens.count("<E>") == len(three_speaker_row["segments"])
    tokenizer.save_pretrained(tmp_path)
    again = AutoTokenizer.from_pretrained(tmp_path)
    assert again(transcript).input_ids == ids
    batch = again([transcript, "none_speech"], padding="max_length", max_length=196, truncation=True)
    short = len(again("none_speech").input_ids)
    assert sum(batch.attention_mask[1]) == short and batch.input_ids[1][short:] == [again.pad_token_id] * (196 - short)


def test_the_pipeline_saves_its_synchformer_framing(pipe, tmp_path):
    padded = CineDubPipeline(**pipe.components, crop="pad")
    padded.save_pretrained(tmp_path / "pad")
    assert json.loads((tmp_path / "pad" / "model_index.json").read_text())["crop"] == "pad"
    loaded = CineDubPipeline.from_pretrained(tmp_path / "pad")
    assert loaded.config.crop == "pad" and loaded.default_crop(None) == "pad"
    assert loaded.default_crop("center_crop") == "center_crop"
    video = make_test_video(tmp_path / "wide.mp4", seconds=1.0, size=(160, 64), audio=False)
    _, default = loaded.encode_video([str(video)], "cpu")
    _, pad = loaded.encode_video([str(video)], "cpu", crop="pad")
    _, center = loaded.encode_video([str(video)], "cpu", crop="center_crop")
    torch.testing.assert_close(default[0], pad[0], rtol=0, atol=0)
    assert not np.allclose(default[0].numpy(), center[0].numpy())

    pipe.save_pretrained(tmp_path / "old")  # a folder from before the setting reads as released
    index = json.loads((tmp_path / "old" / "model_index.json").read_text())
    index.pop("crop", None)
    (tmp_path / "old" / "model_index.json").write_text(json.dumps(index))
    assert CineDubPipeline.from_pretrained(tmp_path / "old").default_crop(None) == "center_crop"
    with pytest.raises(ValueError, match="crop must be 'center_crop'"):
        CineDubPipeline(**pipe.components, crop="letterbox")


def test_letters_tokenizer_spells_out_the_spoken_words_and_keeps_descriptions_whole(three_speaker_row):
    transcript = three_speaker_row["trans_cap"]
    words, letters = (train_synth_tokenizer([], spoken=s) for s in ("words", "letters"))
    spoken = three_speaker_row["segments"][0]["text"]
    description = transcript.split("<S>")[0]
    assert len(letters.tokenize(spoken)) > 2 * len(words.tokenize(spoken))  # spelt out, not merged
    assert letters.tokenize(description) == words.tokenize(description)  # the descriptions as before
    ids = letters(transcript).input_ids
    assert letters.unk_token_id not in ids and len(ids) <= 196
    tokens = letters.convert_ids_to_tokens(ids)
    assert tokens.count("<S>") == tokens.count("<E>") == len(three_speaker_row["segments"])
    with pytest.raises(ValueError, match="spoken must be one of"):
        train_synth_tokenizer([], spoken="phonemes")
