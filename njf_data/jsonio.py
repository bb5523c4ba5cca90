"""JSON files of the format: canonical hashing, schema validation and atomic writes."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema

from njf_data.errors import SchemaError

_HASH_CHUNK = 1 << 20


def canonical_json(value: Any) -> bytes:
    """Serialise ``value`` so equal values give equal bytes (sorted keys, no spaces)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def sha256_json(value: Any) -> str:
    """Hex sha256 of the canonical JSON of ``value``; the basis of every stage key."""
    return hashlib.sha256(canonical_json(value)).hexdigest()


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in chunks so memory stays flat."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    """Load ``schemas/<name>`` (installed as the package ``njf_schemas``)."""
    text = resources.files("njf_schemas").joinpath(name).read_text()
    schema = json.loads(text)
    jsonschema.Draft202012Validator.check_schema(schema)
    return schema


def schema_problems(value: Any, schema_name: str) -> list[str]:
    """Every way ``value`` fails ``schema_name``, each as 'json.path: message'."""
    validator = jsonschema.Draft202012Validator(load_schema(schema_name))
    errors = sorted(validator.iter_errors(value), key=lambda e: list(e.absolute_path))
    return [f"{e.json_path}: {e.message}" for e in errors]


def validate(value: Any, schema_name: str, source: Path | str) -> None:
    """Raise :class:`SchemaError` naming ``source`` and the first problem found."""
    problems = schema_problems(value, schema_name)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise SchemaError(
            f"{source} does not match {schema_name}: {problems[0]}{more}; "
            "fix the file or recreate it with njf"
        )


def read_json(path: Path, schema_name: str | None = None) -> Any:
    """Read a JSON file, optionally validated; errors name the file and what is wrong."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise SchemaError(f"{path} does not exist") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise SchemaError(
            f"{path} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}); "
            "fix the file or recreate it with njf"
        ) from None
    if schema_name is not None:
        validate(value, schema_name, path)
    return value


def write_json_atomic(path: Path, value: Any, schema_name: str | None = None) -> None:
    """Write JSON so a reader sees the old file or the new one, never a half-written one.

    The value is validated before anything touches the disk, written to a temporary file
    in the same directory, then renamed over ``path``.
    """
    path = Path(path)
    if schema_name is not None:
        validate(value, schema_name, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(value, f, indent=2, sort_keys=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
