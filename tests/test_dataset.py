"""The dataset directory: create, open, manifest schema, format version compatibility."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import camera_infos, make_manifest
from njf_data.dataset import FORMAT_VERSION, MANIFEST_NAME, Dataset, check_format_version
from njf_data.errors import DatasetError, FormatVersionError, SchemaError


def test_create_then_open_round_trips_the_manifest(tmp_path: Path) -> None:
    manifest = make_manifest(camera_infos(2), episodes=2, observations=4)
    Dataset.create(tmp_path / "ds", manifest)
    opened = Dataset.open(tmp_path / "ds")
    assert opened.manifest == manifest
    assert opened.manifest.format_version == FORMAT_VERSION
    assert [e.steps for e in opened.manifest.episodes] == [3, 3]


def test_create_refuses_an_existing_dataset_or_a_non_empty_folder(tmp_path: Path) -> None:
    manifest = make_manifest(camera_infos(1), 1, 2)
    Dataset.create(tmp_path / "ds", manifest)
    with pytest.raises(DatasetError, match="already an njf dataset"):
        Dataset.create(tmp_path / "ds", manifest)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="exists and is not empty"):
        Dataset.create(tmp_path / "other", manifest)


def test_invalid_manifest_creates_nothing(tmp_path: Path) -> None:
    manifest = make_manifest(camera_infos(1), 1, 2)
    bad = manifest.__class__(**{**manifest.__dict__, "name": ""})
    with pytest.raises(SchemaError, match=r"does not match dataset.schema.json: \$.name"):
        Dataset.create(tmp_path / "ds", bad)
    assert not (tmp_path / "ds").exists()


def _write_raw_manifest(root: Path, change) -> Path:
    Dataset.create(root, make_manifest(camera_infos(1), 1, 2))
    raw = json.loads((root / MANIFEST_NAME).read_text())
    change(raw)
    (root / MANIFEST_NAME).write_text(json.dumps(raw))
    return root


def test_manifest_failing_its_schema(tmp_path: Path) -> None:
    root = _write_raw_manifest(tmp_path / "ds", lambda m: m["cameras"][0].update(width=-3))
    with pytest.raises(SchemaError, match=r"njf-dataset.json does not match dataset.schema.json: "
                                          r"\$.cameras\[0\].width: -3 is less than the minimum of 1"):
        Dataset.open(root)


def test_newer_major_version_names_both_versions_and_what_to_do(tmp_path: Path) -> None:
    root = _write_raw_manifest(tmp_path / "ds", lambda m: m.update(format_version="2.1.0"))
    with pytest.raises(FormatVersionError, match=r"dataset format 2.1.0 is newer than this njf \(.*\) supports "
                                                 r"\(format 1.x\); upgrade njf"):
        Dataset.open(root)


def test_newer_minor_version_opens(tmp_path: Path) -> None:
    def newer_minor(m: dict) -> None:
        m["format_version"] = "1.7.0"
        m["a_key_from_the_future"] = {"anything": 1}

    root = _write_raw_manifest(tmp_path / "ds", newer_minor)
    assert Dataset.open(root).manifest.format_version == "1.7.0"


def test_older_major_and_garbage_versions(tmp_path: Path) -> None:
    with pytest.raises(FormatVersionError, match=r"dataset format 0.9.0 is older .* \(format 1.x\)"):
        check_format_version("0.9.0", "x")
    with pytest.raises(FormatVersionError, match="is not a MAJOR.MINOR.PATCH version"):
        check_format_version("one", "x")


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="is not a directory"):
        Dataset.open(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="has no njf-dataset.json"):
        Dataset.open(tmp_path)


def test_duplicate_camera_ids_are_refused(tmp_path: Path) -> None:
    cameras = camera_infos(2)
    manifest = make_manifest(cameras, 1, 2)
    duplicate = manifest.__class__(**{**manifest.__dict__, "cameras": manifest.cameras[:1] * 2})
    with pytest.raises(DatasetError, match="camera 'cam00' appears more than once"):
        Dataset.create(tmp_path / "ds", duplicate)
