"""Mel-cepstral distortion with the released settings (pymcd's `Calculate_MCD`, modes "dtw" and "dtw_sl").

Both wavs are read at 22,050 Hz (the generated one first cut to the truth's duration, see `audio.load_audio`).
Per frame (WORLD, 5 ms frame period: DIO f0, StoneMask refinement, CheapTrick spectral envelope with fft 512), the
mel-cepstrum of order 13 with alpha 0.65 (SPTK `mcep`, itype 3, etype 1, eps 1e-8, no iterations) gives c0..c13.
fastdtw (radius 1, Euclidean) aligns the two sequences on c1..c13; along the path P,

    MCD-DTW    = (10 / ln 10) * sqrt(2) * (1 / |P|) * sum_{(i, j) in P} || c_gen[i] - c_truth[j] ||_2   (c0..c13)
    MCD-DTW-SL = MCD-DTW * max(N_gen, N_truth) / min(N_gen, N_truth)                        (N: frame counts)

in dB. pyworld and pysptk are the libraries pymcd calls; only its file loading is replaced (the aperiodicity that
`pyworld.wav2world` also computes is not needed for the envelope, so it is skipped).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..utils import import_optional

MCD_SAMPLE_RATE = 22050
FRAME_PERIOD_MS = 5.0
FFT_SIZE = 512
ORDER, ALPHA = 13, 0.65
DB_CONSTANT = 10.0 / math.log(10.0) * math.sqrt(2.0)


def mel_cepstrum(audio: np.ndarray, sample_rate: int = MCD_SAMPLE_RATE) -> np.ndarray:
    """[frames, 14] mel-cepstra (c0..c13) of the WORLD spectral envelope, pymcd's `wav2mcep_numpy`."""
    with warnings.catch_warnings():  # pyworld imports pkg_resources, which warns that it is deprecated
        warnings.simplefilter("ignore", UserWarning)
        pysptk = import_optional("pysptk", why="MCD")
        pyworld = import_optional("pyworld", why="MCD")

    x = np.asarray(audio, np.float64)
    coarse_f0, times = pyworld.dio(x, sample_rate, frame_period=FRAME_PERIOD_MS)
    f0 = pyworld.stonemask(x, coarse_f0, times, sample_rate)
    envelope = pyworld.cheaptrick(x, f0, times, sample_rate, fft_size=FFT_SIZE)
    return pysptk.sptk.mcep(envelope, order=ORDER, alpha=ALPHA, maxiter=0, etype=1, eps=1.0e-8, min_det=0.0, itype=3)


def mcd_dtw(generated: np.ndarray, truth: np.ndarray, sample_rate: int = MCD_SAMPLE_RATE) -> tuple[float, float]:
    """(MCD-DTW, MCD-DTW-SL) in dB between two waveforms at `sample_rate` (22,050 Hz as released)."""
    fastdtw = import_optional("fastdtw", why="MCD").fastdtw
    euclidean = import_optional("scipy.spatial.distance", why="MCD").euclidean

    a, b = mel_cepstrum(generated, sample_rate), mel_cepstrum(truth, sample_rate)
    _, path = fastdtw(a[:, 1:], b[:, 1:], dist=euclidean)
    i, j = np.array(path).T
    mcd = DB_CONSTANT * float(np.sqrt(((a[i] - b[j]) ** 2).sum(-1)).mean())
    return mcd, mcd * max(len(a), len(b)) / min(len(a), len(b))
