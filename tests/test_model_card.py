"""Model cards: the converted, trained, LoRA and fused cards parse back, carry every component's licence and the
limitations, keep their tags unique when re-saved, and their usage snippet runs."""

import re

import pytest
from huggingface_hub import ModelCard

from cinedub_diffusers import model_card
from cinedub_diffusers.model_card import (
    converted_model_card,
    fused_model_card,
    lora_model_card,
    trained_model_card,
    vae_model_card,
)
from cinedub_diffusers.testing import make_test_video, tiny_pipeline

HYPERPARAMETERS = {
    "learning_rate": 1e-4,
    "train_batch_size": 2,
    "output_dir": "out",
    "hub_token": "hf_SECRET",
    "target_modules": ["to_q", "to_v"],
    "report_to": None,
}
COMPONENTS = [
    "audio_text_encoder",
    "audio_tokenizer",
    "image_encoder",
    "scheduler",
    "text_encoder",
    "tokenizer",
    "transformer",
    "vae",
    "video_encoder",
]


def _cards() -> dict[str, str]:
    trained = dict(hyperparameters=HYPERPARAMETERS, num_train_rows=120, num_steps=500, datasets=["cinedub-synth"])
    lora = trained | dict(rank=4, lora_alpha=8.0, target_modules=["to_q", "to_v"], results={"speaker_sim": 0.8})
    return {
        "converted": converted_model_card("step=300000.ckpt", False, "float32", COMPONENTS, 1234),
        "trained": trained_model_card(
            base_model="Dalision/cinedub", stage="linguistic", components=COMPONENTS, **trained
        ),
        "scratch": trained_model_card(base_model=None, stage="ambient", components=COMPONENTS, **trained),
        "lora": lora_model_card(base_model="org/cinedub-synth", **lora),
    }


@pytest.mark.parametrize("kind", ["converted", "trained", "scratch", "lora"])
def test_card_parses_and_carries_the_licences_and_limitations(kind):
    text = _cards()[kind]
    card = ModelCard(text)
    data = card.data.to_dict()
    assert data["library_name"] == "diffusers" and data["pipeline_tag"] == "text-to-audio"
    assert data["license"] == "other" and data["license_name"] == "cinedub-components"
    licenses = data["component_licenses"]
    assert licenses["video_encoder"] == "cc-by-nc-4.0"
    assert licenses["text_encoder"] == "gemma" and licenses["audio_text_encoder"] == "apache-2.0"
    assert licenses["image_encoder"] == "apple-sample-code-license"
    assert "MIT" not in card.text
    for needle in ("CC BY-NC 4.0", "Gemma Terms of Use", "Apple Sample Code License", "10 s", "English", "consent"):
        assert needle in card.text, needle
    assert len(data["tags"]) == len(set(data["tags"])) and "cinedub" in data["tags"]


def test_base_model_and_relation_follow_the_kind():
    cards = {kind: ModelCard(text).data.to_dict() for kind, text in _cards().items()}
    assert cards["converted"]["base_model"] == "Dalision/cinedub"
    assert cards["trained"]["base_model"] == "Dalision/cinedub"
    assert cards["trained"]["base_model_relation"] == "finetune"
    assert "base_model" not in cards["scratch"] and "base_model_relation" not in cards["scratch"]
    assert cards["scratch"]["component_licenses"]["transformer"] == "other"  # the trainer's weights, not the release
    assert cards["lora"]["base_model"] == "org/cinedub-synth" and cards["lora"]["base_model_relation"] == "adapter"
    assert "lora" in cards["lora"]["tags"] and cards["lora"]["datasets"] == ["cinedub-synth"]
    # the release's DiT licence only where the base is the release; another base's DiT and VAE are that model's
    assert cards["trained"]["component_licenses"]["transformer"] == "see Dalision/cinedub"
    assert cards["lora"]["component_licenses"]["transformer"] == "other"
    assert "from `org/cinedub-synth`: its licence" in _cards()["lora"]


def test_training_details_and_results_are_in_the_body_without_secrets():
    lora = ModelCard(_cards()["lora"]).text
    assert "| rank | 4 |" in lora and "`to_q`, `to_v`" in lora and "| speaker_sim | 0.8 |" in lora
    assert "optimisation steps: 500" in lora and "training rows: 120" in lora
    assert "`learning_rate` | `0.0001`" in lora
    for text in _cards().values():
        assert "hf_SECRET" not in text and "hub_token" not in text


def test_resaving_keeps_the_card_and_its_tags(tmp_path):
    for kind, text in _cards().items():
        path = tmp_path / f"{kind}.md"
        ModelCard(text).save(path)
        again = ModelCard.load(path)
        again.save(path)
        assert ModelCard.load(path).data.tags == ModelCard(text).data.tags, kind
        assert path.read_text() == str(ModelCard(text)), kind


def test_fused_card_merges_tags_and_datasets_once():
    cards = _cards()
    text = fused_model_card(
        base_model=None,
        base_card=cards["trained"],
        lora_cards=[cards["lora"], cards["lora"], None],
        loras=[("speaker_a", 1.0), ("speaker_b", 0.5)],
        components=COMPONENTS,
    )
    data = ModelCard(text).data.to_dict()
    tags = data["tags"]
    assert len(tags) == len(set(tags)) and {"lora", "lora-fused", "stage-linguistic"} <= set(tags)
    assert data["datasets"] == ["cinedub-synth"] and data["base_model"] == "Dalision/cinedub"
    assert "weight 0.5" in text and data["base_model_relation"] == "merge"


def _snippet(text: str) -> str:
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def test_usage_snippet_runs(tmp_path):
    folder = tmp_path / "model"
    tiny_pipeline().save_pretrained(folder)
    video = make_test_video(tmp_path / "scene.mp4", seconds=1.0)
    code = _snippet(_cards()["trained"])
    code = code.replace(model_card.MODEL_PATH, str(folder)).replace(model_card.VIDEO_PATH, str(video))
    code = code.replace(model_card.SNIPPET_STEPS, "num_inference_steps=2")
    scope: dict = {}
    exec(compile(code, "snippet", "exec"), scope)  # noqa: S102 - the card's own snippet
    assert scope["audio"].shape == (1, 16000)


def test_vae_card_has_one_runnable_snippet(tmp_path):
    text = vae_model_card(base_model=None, hyperparameters={"learning_rate": 1e-4}, num_train_clips=3, num_steps=4)
    assert text.count("```python") == 1 and ModelCard(text).data.component_licenses == {"vae": "other"}
    tiny_pipeline().vae.save_pretrained(tmp_path / "vae")
    scope: dict = {}
    exec(_snippet(text).replace(model_card.MODEL_PATH, str(tmp_path / "vae")), scope)  # noqa: S102
    assert type(scope["vae"]).__name__ == "AutoencoderOobleck"


def test_synth_tiny_card_command_names_the_options_that_shaped_the_model():
    from cinedub_diffusers.model_card import _learning_synth_command

    settings = {"stage2_steps": 7200, "alignment_loss_weight": 1.0, "transcript_tokens": "letters", "dit_width": 128}
    command = _learning_synth_command(settings, 3)
    assert "--corpus_version 3 --stage2_steps 7200 --alignment_loss_weight 1.0 --transcript_tokens letters" in command
    assert "--dit_width" not in command and "--quick" not in command
    older = _learning_synth_command({"stage2_steps": 7200, "quick": True}, 2)  # a record from before the options
    assert older.endswith("learning_synth --quick --corpus_version 2 --stage2_steps 7200 --ship DIR`")
