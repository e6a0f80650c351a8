"""Media I/O on PyAV and soundfile: read and resample audio, write wav files atomically."""

from __future__ import annotations

import os
from pathlib import Path

import av
import numpy as np
import soundfile as sf

from ._files import write_atomic

SAMPLE_RATE = 16000


def _check_file(path: str | os.PathLike, argument: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{argument}: no such file: {path}")
    return path


def resample(audio: np.ndarray, source_rate: int, target_rate: int = SAMPLE_RATE) -> np.ndarray:
    """Band-limited resampling of mono float audio with libswresample (deterministic)."""
    audio = np.ascontiguousarray(audio, dtype=np.float32)
    if source_rate == target_rate or len(audio) == 0:
        return audio
    frame = av.AudioFrame.from_ndarray(audio[None, :], format="flt", layout="mono")
    frame.sample_rate = source_rate
    resampler = av.AudioResampler(format="flt", layout="mono", rate=target_rate)
    out = [f.to_ndarray()[0] for f in resampler.resample(frame)] + [f.to_ndarray()[0] for f in resampler.resample(None)]
    return np.concatenate(out).astype(np.float32)


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE, argument: str = "audio") -> np.ndarray:
    """Decode any common audio (or the audio track of a video) to mono float32 at `sample_rate`.

    Channels are averaged, as the released loader does.
    """
    path = _check_file(path, argument)
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise ValueError(f"{argument}: {path} has no audio track")
            stream = container.streams.audio[0]
            chunks = [frame.to_ndarray().astype(np.float32) for frame in container.decode(stream)]
            rate = stream.codec_context.sample_rate
    except av.error.InvalidDataError:
        raise ValueError(f"{argument}: {path} is not a media file PyAV can read") from None
    if not chunks:
        raise ValueError(f"{argument}: {path} holds no audio samples")
    # planar frames are [channels, n]; packed ones [1, n * channels]
    channels = stream.codec_context.channels or 1
    planar = [c if c.shape[0] == channels else c.reshape(-1, channels).T for c in chunks]
    audio = np.concatenate(planar, axis=1).mean(axis=0)
    return resample(audio, rate, sample_rate)


def write_wav(path: str | os.PathLike, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> Path:
    """Write float audio (`[samples]` or `[channels, samples]`) as 16-bit PCM, via a temporary file."""
    path = Path(path)
    audio = np.asarray(audio, dtype=np.float32)
    data = audio.T if audio.ndim == 2 else audio
    write_atomic(path, lambda tmp: sf.write(tmp, np.clip(data, -1, 1), sample_rate, subtype="PCM_16", format="WAV"))
    return path
