"""Evaluation: the paper's metrics on generated wavs against a manifest's truth (docs/evaluation.md).

It reads wavs, videos and manifests only, and never imports the pipeline, so it scores any system's outputs. The
modules load their libraries (jiwer, meeteval, pocketsphinx, resemblyzer, pyworld, ...: the `eval` extra) when used:

    from cinedub_diffusers.evaluation import evaluate, load_recogniser, load_speaker_encoder
    report = evaluate("results/", "synth/manifest.jsonl", recogniser=load_recogniser("pocketsphinx:cinedub-synth"),
                      speaker_encoder=load_speaker_encoder("resemblyzer"))
"""

from .normalise import normalise_grid, normalise_text, speech_text

METRICS = ("wer", "cpwer", "sim", "mcd", "sync", "onset", "dist")  # what `evaluate(metrics=...)` takes

_LAZY = {
    "evaluate": "report",
    "format_table": "report",
    "plot_report": "report",
    "read_manifest": "report",
    "load_recogniser": "asr",
    "load_speaker_encoder": "speaker",
}
__all__ = ["METRICS", "normalise_grid", "normalise_text", "speech_text", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        return getattr(import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(name)
