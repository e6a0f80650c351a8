"""Evaluation: the paper's metrics on generated wavs against a manifest's truth (see README, Evaluation).

It reads wavs, videos and manifests only, and never imports the pipeline, so it scores any system's outputs. The
modules load their libraries (jiwer, meeteval, pocketsphinx, resemblyzer, pyworld, ...: the `eval` extra) when used.
"""

from .normalise import normalise_grid, normalise_text, speech_text

__all__ = ["evaluate", "format_table", "normalise_grid", "normalise_text", "plot_report", "speech_text"]


def __getattr__(name: str):
    if name in ("evaluate", "format_table", "plot_report"):
        from . import report

        return getattr(report, name)
    raise AttributeError(name)
