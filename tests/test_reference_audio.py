"""Reference-voice packing reproduces the released loader on the fixture's packing cases exactly."""

import numpy as np
import pytest
import soundfile as sf

from cinedub_diffusers.reference_audio import pack_multi, pack_single


@pytest.fixture(scope="module")
def sources(golden, tmp_path_factory):
    folder = tmp_path_factory.mktemp("refs")
    paths = {}
    for name in "abc":
        paths[name] = str(folder / f"{name}.wav")
        sf.write(paths[name], golden[f"pack.src_{name}"].numpy(), 16000, subtype="FLOAT")
    return paths


def _resolve(ref, paths):
    if isinstance(ref, str):
        return paths[ref]
    return [paths[r] if isinstance(r, str) else (paths[r[0]], r[1], r[2]) for r in ref]


@pytest.mark.parametrize(
    "case",
    ["single_long", "single_short", "multi_two_long", "multi_short_long", "multi_triples", "multi_one", "multi_three"],
)
def test_packing_matches_the_released_loader(golden, golden_meta, sources, case):
    spec = golden_meta["packing_cases"][case]
    ref = _resolve(spec["ref"], sources)
    packed = pack_single(ref) if spec["mode"] == "single" else pack_multi(ref)
    expected = golden[f"pack.{case}"][0].numpy()
    assert packed.shape == (48000,)
    np.testing.assert_array_equal(packed, expected)


def test_waveforms_are_accepted_like_files(golden, sources):
    a = golden["pack.src_a"].numpy()
    np.testing.assert_array_equal(pack_single(a), pack_single(sources["a"]))


def test_missing_reference_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="reference_audio: no such file"):
        pack_single(str(tmp_path / "nope.wav"))
