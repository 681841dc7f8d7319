"""Run-config validation: unknown keys and bad values name the file and the field."""

import pytest
import yaml

from focal_prep.cli import main, parse_episodes
from focal_prep.config import load_run_config
from focal_prep.errors import ConfigError


def write(tmp_path, cfg) -> str:
    p = tmp_path / "run.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


BASE = {"dataset": {"root": "data"}, "views": {"geometry": ["image"], "motion": "image"}, "output_root": "out"}


def test_unknown_key_names_file_and_field(tmp_path):
    p = write(tmp_path, {**BASE, "stages": {"geometry": {"teacher": {"mdoe": "crop"}}}})
    with pytest.raises(ConfigError) as e:
        load_run_config(p)
    assert str(p) in str(e.value) and "stages.geometry.teacher.mdoe: unknown key" in str(e.value)


def test_bad_values(tmp_path):
    p = write(tmp_path, {**BASE, "horizon": 0, "views": {"geometry": ["a", "a"], "motion": "a"}})
    with pytest.raises(ConfigError) as e:
        load_run_config(p)
    msg = str(e.value)
    assert "horizon: Input should be greater than or equal to 1" in msg and "views.geometry" in msg and "repeat" in msg


def test_backend_needs_its_params(tmp_path):
    p = write(tmp_path, {**BASE, "stages": {"masks": {"source": "sim"}}})
    with pytest.raises(ConfigError, match=r"run.yaml: stages.masks.sidecar: Field required$"):
        load_run_config(p)


def test_paths_resolve_against_the_config(tmp_path):
    cfg = load_run_config(write(tmp_path, BASE))
    assert cfg.path(cfg.dataset.root) == tmp_path / "data"
    assert cfg.resolved()["dataset"]["root"] == "data"  # kept as written: fingerprints do not depend on the checkout's location


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_run_config(tmp_path / "nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("dataset: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_run_config(p)


def test_cli_reports_config_errors(tmp_path, capsys):
    p = write(tmp_path, {**BASE, "bogus": 1})
    assert main(["run", str(p), "--dry-run"]) == 2
    assert "bogus: unknown key" in capsys.readouterr().err
    assert main(["run", str(write(tmp_path, BASE)), "--dry-run"]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().err


def test_parse_episodes():
    assert parse_episodes("0,2-4, 9") == [0, 2, 3, 4, 9]
    assert parse_episodes(None) is None
