"""The guidance-scale study's pure parts: the energy of the dubs' latents against the truth's, and its arguments."""

from __future__ import annotations

import pytest
import torch

from benchmarks.training_studies import guidance_scales


def test_the_energy_ratio_pools_the_frames_and_reads_the_truth_only_where_a_dub_has_frames():
    truth = [torch.ones(4, 10), torch.ones(4, 6)]
    assert guidance_scales.latent_energy_ratio([torch.ones(4, 10), torch.ones(4, 6)], truth) == pytest.approx(1.0)
    louder = [3 * torch.ones(4, 10), torch.zeros(4, 6)]  # 9 x 40 over 64 true squares
    assert guidance_scales.latent_energy_ratio(louder, truth) == pytest.approx(360 / 64)
    shorter = [2 * torch.ones(4, 5)]  # the truth's frames past the dub's length are not counted
    assert guidance_scales.latent_energy_ratio(shorter, [torch.cat([torch.ones(4, 5), 9 * torch.ones(4, 5)], 1)]) == 4


def test_bad_scales_and_an_existing_output_are_refused_before_any_work(tmp_path, capsys):
    base = ["--model", "m", "--features", "f", "--manifest", "t.jsonl", "--out", str(tmp_path / "new")]
    assert guidance_scales.parse_args([*base, "--scales", "1, 2.5,7"]).scales == [1.0, 2.5, 7.0]
    for scales, message in (
        ("1,x", "--scales: must be a number"),
        ("-1", "must be a finite number >= 0"),
        (",", "at least one"),
    ):
        with pytest.raises(SystemExit):
            guidance_scales.parse_args([*base, "--scales", scales])
        assert message in capsys.readouterr().err
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "guidance_scales.json").write_text("{}")
    with pytest.raises(SystemExit):
        guidance_scales.parse_args([*base[:-1], str(tmp_path / "old")])
    assert "--overwrite" in capsys.readouterr().err
