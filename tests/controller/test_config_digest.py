"""The controller config digest: of the validated configuration, not of the file's bytes."""

from __future__ import annotations

from services.controller.config import (
    DEFAULT_TEMPLATES,
    config_digest,
    load_config,
    loaded_digest,
)


def test_the_digest_follows_the_configuration_not_the_file(tmp_path):
    text = DEFAULT_TEMPLATES.read_text(encoding="utf-8")
    same = tmp_path / "same.toml"
    same.write_text("# a comment changes no setting\n" + text, encoding="utf-8")
    shipped = config_digest(load_config())
    assert len(shipped) == 16
    assert config_digest(load_config(same)) == shipped
    assert loaded_digest(same) == loaded_digest() == shipped
    assert config_digest(load_config(road_margin_m=0.2)) != shipped
    edited = tmp_path / "edited.toml"
    edited.write_text(text.replace("road_margin_m = 0.1", "road_margin_m = 0.2"), encoding="utf-8")
    assert "road_margin_m = 0.2" in edited.read_text(encoding="utf-8")
    assert loaded_digest(edited) != shipped
