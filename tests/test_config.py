"""Training configuration files: TOML, YAML and JSON give the same settings; bad files fail in one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from njf_data.errors import NjfError
from njf_model.config import TrainConfig, load_config

SETTINGS_YAML = """\
# the recipe without the input's randomisation
steps: 8000
background_probability: 0
patch_probability: 0.0
model:
  width: 128
  encoder_widths: [32, 64, 128, 256]
"""

SETTINGS_TOML = """\
steps = 8000
background_probability = 0
patch_probability = 0.0

[model]
width = 128
encoder_widths = [32, 64, 128, 256]
"""

SETTINGS_JSON = {"steps": 8000, "background_probability": 0, "patch_probability": 0.0,
                 "model": {"width": 128, "encoder_widths": [32, 64, 128, 256]}}


def _written(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_yaml_config_sets_top_level_and_model_settings(tmp_path: Path) -> None:
    config = load_config(_written(tmp_path, "recipe.yaml", SETTINGS_YAML))
    assert config.steps == 8000
    assert config.background_probability == 0.0 and isinstance(config.background_probability, float)
    assert config.model.width == 128
    assert config.model.encoder_widths == (32, 64, 128, 256)
    assert config.learning_rate == TrainConfig().learning_rate  # what the file does not name keeps its default


@pytest.mark.parametrize("name", ["recipe.yml", "recipe.toml", "recipe.json"])
def test_toml_json_and_both_yaml_suffixes_give_the_same_config(tmp_path: Path, name: str) -> None:
    text = {".yml": SETTINGS_YAML, ".toml": SETTINGS_TOML, ".json": json.dumps(SETTINGS_JSON)}[Path(name).suffix]
    assert load_config(_written(tmp_path, name, text)) == load_config(_written(tmp_path, "a.yaml", SETTINGS_YAML))


def test_command_line_overrides_win_over_the_file(tmp_path: Path) -> None:
    config = load_config(_written(tmp_path, "recipe.yaml", SETTINGS_YAML), ["steps=200", "model.width=64"])
    assert (config.steps, config.model.width) == (200, 64)
    assert config.model.encoder_widths == (32, 64, 128, 256)


def test_an_empty_yaml_file_is_the_defaults(tmp_path: Path) -> None:
    assert load_config(_written(tmp_path, "empty.yaml", "# nothing yet\n")) == TrainConfig()


@pytest.mark.parametrize("name, text, message", [
    ("bad.yaml", "steps: [1, 2\n", "is not valid YAML"),
    ("bad.toml", "steps = = 3\n", "is not valid TOML"),
    ("bad.json", "{steps: 3}", "is not valid JSON"),
    ("list.yaml", "- steps\n- 3\n", "must hold named settings (key: value), not a list"),
    ("unknown.yaml", "stepz: 3\n", "unknown setting 'stepz'"),
    ("typed.yaml", "steps: many\n", "setting steps='many' is not a valid int"),
])
def test_a_bad_config_file_is_refused_in_one_line_that_names_the_problem(tmp_path: Path, name: str, text: str,
                                                                         message: str) -> None:
    with pytest.raises(NjfError) as error:
        load_config(_written(tmp_path, name, text))
    assert message in str(error.value)
    assert "\n" not in str(error.value)


def test_a_missing_config_file_says_to_check_the_path(tmp_path: Path) -> None:
    with pytest.raises(NjfError, match="cannot read the config .*missing.yaml .*check the path"):
        load_config(tmp_path / "missing.yaml")


def test_the_shipped_accuracy_recipe_is_the_documented_command_line() -> None:
    recipe = Path(__file__).parent.parent / "examples" / "train-poppy-accuracy.yaml"
    command_line = ["steps=11000", "background_probability=0", "patch_probability=0", "input_view_fraction=0.75",
                    "sample_box_quantile=0.001",
                    "threads=2"]
    assert load_config(recipe) == load_config(None, command_line)
    assert load_config(recipe) != TrainConfig()


def test_the_shipped_command_recipe_is_the_documented_command_line() -> None:
    recipe = Path(__file__).parent.parent / "examples" / "train-poppy-command.yaml"
    command_line = ["steps=10000", "background_probability=0", "patch_probability=0", "input_view_fraction=0.75",
                    "sample_box_quantile=0.001", "threads=2", "model.command_input=true",
                    "model.command_geometry=true"]
    assert load_config(recipe) == load_config(None, command_line)
