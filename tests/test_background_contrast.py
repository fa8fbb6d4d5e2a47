"""benchmarks/background_contrast.py: the colour difference between the agent and the footage behind it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import background_contrast as bc  # noqa: E402


def test_lab_of_white_black_and_orange():
    np.testing.assert_allclose(bc.lab(np.array([255, 255, 255], np.uint8)), [100, 0, 0], atol=0.5)
    np.testing.assert_allclose(bc.lab(np.array([0, 0, 0], np.uint8)), [0, 0, 0], atol=0.5)
    orange = bc.lab(np.array([230, 150, 60], np.uint8))
    assert orange[1] > 10 and orange[2] > 40  # red-ish and yellow-ish: positive a and b


def test_agent_contrast_is_zero_on_its_own_colour_and_large_on_black():
    obs = np.zeros((8, 8, 3), np.uint8)
    obs[2:5, 3:6] = (230, 150, 60)  # a 3 x 3 orange agent on a black skybox
    mask = np.ones((8, 8), bool)
    mask[2:5, 3:6] = False
    same = bc.agent_contrast(obs, mask, np.full((8, 8, 3), (230, 150, 60), np.uint8))
    black = bc.agent_contrast(obs, mask, np.zeros(3, np.uint8))
    assert same.shape == black.shape == (9,)
    np.testing.assert_allclose(same, 0, atol=1e-4)
    assert black.min() > 50
    assert bc.summarize([same]) == {"mean_delta_e": pytest.approx(0, abs=1e-4), "hidden_share": 1.0,
                                    "agent_pixels": 9}
    assert bc.summarize([black])["hidden_share"] == 0.0
    with pytest.raises(ValueError, match="disagree"):
        bc.agent_contrast(obs, mask[:4], black)


@pytest.mark.slow
def test_every_builtin_video_of_cartpole_gets_a_row(tmp_path):
    from btrl.envs.backgrounds import list_videos

    rows = bc.main(["--frames", "2", "--size", "32", "--json", str(tmp_path / "c.json")])
    videos = [r["video"] for r in rows]
    assert videos == ["clean", *list_videos("builtin", "train"), *list_videos("builtin", "eval")]
    assert all(r["agent_pixels"] > 0 and 0 <= r["hidden_share"] <= 1 and r["mean_delta_e"] > 0 for r in rows)
    assert json.loads((tmp_path / "c.json").read_text())["rows"] == rows
