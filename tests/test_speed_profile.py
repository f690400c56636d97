"""recipes/speed_profile.py: the speed distribution that tells a pinned policy from one that adapts."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import speed_profile  # noqa: E402

from dsmop_torchrl.envs import ENV_ID_V0, ENV_ID_V1  # noqa: E402
from dsmop_torchrl.eval.policies import ConstantPolicy  # noqa: E402


def test_histogram_by_hand():
    h = speed_profile.speed_histogram([0.1, 2.4, 2.6, 19.0, 21.0, 22.4, 31.0])
    assert h["bins"][0.0] == pytest.approx(2 / 7) and h["bins"][5.0] == pytest.approx(1 / 7)
    assert h["bins"][20.0] == pytest.approx(3 / 7) and h["bins"][30.0] == pytest.approx(1 / 7)
    assert h["top_share"] == pytest.approx(3 / 7) and sum(h["bins"].values()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="no speeds"):
        speed_profile.speed_histogram([])


def test_v0_pins_a_slow_policy_to_20_while_v1_lets_it_slow_down():
    slower = ConstantPolicy(4)()  # SLOWER at every step
    v0 = speed_profile.speed_profile(slower, {}, ENV_ID_V0, "high", 2)
    v1 = speed_profile.speed_profile(slower, {}, ENV_ID_V1, "high", 2)
    assert v0["bins"][20.0] > 0.9  # the v0 floor
    assert v1["bins"][0.0] > 0.5 and v1["mean"] < 10.0
