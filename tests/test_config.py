"""Config tree: presets, (de)serialisation, validation with clear errors."""
from __future__ import annotations

import json

import pytest

from bufferx import BufferXConfig, ConfigError, get_preset


def test_presets_and_round_trip(tmp_path):
    lite = get_preset("lite")
    assert lite.solver.name == "kiss" and lite.early_exit.enabled
    default = get_preset("default")
    assert default.solver.name == "ransac" and default.early_exit.enabled and default.early_exit.rule == "confidence"
    assert default.network.architecture != "compact" and default.early_exit.first_scale == "global"
    path = tmp_path / "cfg.json"
    path.write_text(lite.to_json())
    assert BufferXConfig.from_file(path) == lite


def test_none_means_estimate_and_pinning_works():
    cfg = BufferXConfig()
    assert cfg.bootstrap.voxel_size is None and cfg.bootstrap.radii is None and cfg.bootstrap.gravity_aligned is None
    pinned = cfg.replace(bootstrap={"voxel_size": 0.05, "radii": [1.0, 0.5, 0.25], "gravity_aligned": True})
    assert pinned.bootstrap.voxel_size == 0.05 and pinned.bootstrap.radii == (1.0, 0.5, 0.25)
    assert cfg.bootstrap.voxel_size is None  # frozen: replace returns a copy


@pytest.mark.parametrize(
    "data, words",
    [
        ({"solver": {"name": "magic"}}, ["solver.name", "magic"]),
        ({"solver": {"nam": "kiss"}}, ["unknown key", "nam"]),
        ({"keypoints": {"num_keypoints": 1.5}}, ["integer"]),
        ({"bootstrap": {"voxel_size": "small"}}, ["bootstrap.voxel_size", "number"]),
        ({"scales": ["global", "huge"]}, ["huge"]),
        ({"early_exit": {"enabled": "yes"}}, ["true/false"]),
        ({"consensus": {"triple_hypotheses": "always"}}, ["consensus.triple_hypotheses", "always"]),
        ({"consensus": {"triple_seeds": 0}}, ["triple_seeds", "off"]),
    ],
)
def test_bad_values_raise_config_error_naming_the_key(data, words):
    with pytest.raises(ConfigError) as info:
        BufferXConfig.from_dict(data)
    for word in words:
        assert word in str(info.value)


def test_unknown_preset_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset"):
        get_preset("fastest")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        BufferXConfig.from_file(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        BufferXConfig.from_file(tmp_path / "missing.json")


def test_config_is_json_serialisable():
    assert json.loads(BufferXConfig().to_json())["solver"]["ransac_iterations"] == 50_000
