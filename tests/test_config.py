import pytest

from vio.config import PRESETS, PipelineOptions, from_dict, load_config
from vio.errors import ConfigError


def test_defaults_and_presets():
    cfg = load_config(None)
    assert cfg.pipeline == PipelineOptions()
    for name in PRESETS:
        c = load_config(name)
        assert c.preset == name
        # the YAML form round-trips
        assert from_dict(c.to_dict()).to_dict() == c.to_dict()
    assert load_config("euroc-mono").pipeline.cameras == "mono"
    assert load_config("euroc-stereo").pipeline.cameras == "stereo"


def test_unknown_keys_rejected(tmp_path):
    with pytest.raises(ConfigError, match="unknown key.*camras"):
        from_dict({"pipeline": {"camras": "mono"}})
    with pytest.raises(ConfigError, match="unknown section"):
        from_dict({"pipelines": {}})
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"frontend": {"no_such_field": 1}})
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"backend": {"no_such_field": 1}})


def test_type_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"pipeline\.cameras: expected one of"):
        from_dict({"pipeline": {"cameras": "tri"}})
    with pytest.raises(ConfigError, match=r"pipeline\.max_lost_s: expected a number"):
        from_dict({"pipeline": {"max_lost_s": "long"}})
    with pytest.raises(ConfigError, match=r"pipeline\.progress: expected true or false"):
        from_dict({"pipeline": {"progress": 3}})
    with pytest.raises(ConfigError, match="neither a preset"):
        load_config("nope")
    with pytest.raises(ConfigError, match="unknown preset"):
        from_dict({"preset": "nope"})


def test_file_with_preset_and_override(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("preset: euroc-stereo\npipeline:\n  max_lost_s: 5\n")
    cfg = load_config(f)
    assert cfg.pipeline.cameras == "stereo" and cfg.pipeline.max_lost_s == 5.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("pipeline: [1, 2\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_config(bad)


def test_replace():
    cfg = load_config(None).replace(pipeline={"cameras": "mono"})
    assert cfg.pipeline.cameras == "mono"


def test_cli_config_show(capsys):
    from vio.cli import main

    assert main(["config", "show", "euroc-mono"]) == 0
    out = capsys.readouterr().out
    assert "pipeline:" in out and "frontend:" in out and "backend:" in out
    assert main(["config", "show", "nope"]) == 2
