"""``smsp train --set SECTION.FIELD=VALUE``: typed overrides of any config field."""

from __future__ import annotations

import pytest

from models.cli import main
from models.config import get_config, parse_settings
from schemas.errors import ConfigError


def test_settings_are_typed_by_the_field_they_name():
    cfg = get_config("tiny")
    out = parse_settings(
        cfg,
        [
            "model.candidates=1",
            "model.bind_zones=false",
            "loss.w_obs=0.5",
            "model.image_size=64,96",
            "train.scheduled_sampling=sequential",
        ],
    )
    assert out == {
        "model": {"candidates": 1, "bind_zones": False, "image_size": (64, 96)},
        "loss": {"w_obs": 0.5},
        "train": {"scheduled_sampling": "sequential"},
    }
    assert cfg.replace(**out).model.candidates == 1


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("candidates=1", "SECTION.FIELD=VALUE"),
        ("model.candidates", "SECTION.FIELD=VALUE"),
        ("optim.lr=1", "SECTION.FIELD=VALUE"),
        ("model.nope=1", "no field 'nope'"),
        ("model.candidates=two", "expected an integer"),
        ("model.bind_zones=maybe", "expected a bool"),
    ],
)
def test_a_bad_setting_is_a_config_error(setting, message):
    with pytest.raises(ConfigError, match=message):
        parse_settings(get_config("tiny"), [setting])


def test_the_cli_reports_a_bad_setting_in_one_line(tmp_path, capsys):
    (tmp_path / "train").mkdir()
    assert main(["train", str(tmp_path), "--set", "model.candidates=two"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected an integer" in err[0]
