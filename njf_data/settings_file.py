"""Settings files a user writes by hand (a training config, an import mapping): TOML, YAML or JSON.

The file's suffix says which: ``.toml``, ``.yaml`` or ``.yml``, anything else JSON. Each kind
is read by its usual library (tomllib, PyYAML's safe loader, json), and every failure is one
line that names the file, the kind and what to do.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import yaml

from njf_data.errors import NjfError


def settings_kind(path: Path) -> str:
    """"TOML", "YAML" or "JSON", from the file's suffix."""
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return "TOML"
    if suffix in (".yaml", ".yml"):
        return "YAML"
    return "JSON"


def read_settings_document(path: Path | str, what: str, error: type[NjfError] = NjfError) -> dict:
    """The settings in ``path`` as a dict; ``what`` names the file in messages ("config", "mapping file")."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise NjfError(f"cannot read the {what} {path} ({e.strerror}); check the path") from None
    kind = settings_kind(path)
    try:
        if kind == "TOML":
            document = tomllib.loads(text)
        elif kind == "YAML":
            document = yaml.safe_load(text)
        else:
            document = json.loads(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError, json.JSONDecodeError) as e:
        detail = " ".join(str(e).split())  # YAML's messages span lines; the error is one line
        raise error(f"{path} is not valid {kind} ({detail}); fix the {what}") from None
    if document is None:
        document = {}  # an empty YAML file: no settings
    if not isinstance(document, dict):
        raise error(f"{path}: the {what} must hold named settings (key: value), not a {type(document).__name__}; "
                    f"fix the {what}")
    return document
