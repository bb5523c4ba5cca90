"""`njf validate`: check a dataset's JSON against its schemas and its files against their records.

Problems are collected, not raised one at a time, so a user sees everything wrong at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from njf_data.capture import EpisodeReader
from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import sha256_file
from njf_data.stages import read_record, recorded_stage_names


@dataclass
class ValidationReport:
    dataset: str
    problems: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=lambda: {"stage_records": 0, "output_files": 0,
                                                              "episodes": 0, "observations": 0})

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict:
        return {"dataset": self.dataset, "ok": self.ok, "problems": self.problems, "checked": self.checked}


def validate_dataset(root: Path | str, *, check_hashes: bool = True, read_captures: bool = True) -> ValidationReport:
    """Validate everything in the dataset at ``root``.

    An unreadable manifest raises (nothing else can be checked without it). Stage records
    must match their schema and every file they list must exist with its recorded size
    (and sha256 unless ``check_hashes`` is off). Every capture file the manifest lists
    must decode fully and agree with the manifest (unless ``read_captures`` is off).
    """
    dataset = Dataset.open(root)
    report = ValidationReport(str(dataset.root))
    _check_records(dataset, report, check_hashes)
    if read_captures:
        _check_captures(dataset, report)
    return report


def _check_records(dataset: Dataset, report: ValidationReport, check_hashes: bool) -> None:
    for name in recorded_stage_names(dataset):
        try:
            record = read_record(dataset, name)
        except NjfError as e:
            report.problems.append(str(e))
            continue
        report.checked["stage_records"] += 1
        for unit, unit_record in record.units.items():
            for rel, meta in unit_record["outputs"].items():
                path = dataset.path(rel)
                report.checked["output_files"] += 1
                if not path.is_file():
                    report.problems.append(f"{path}: missing, though stage {name!r} committed it (unit {unit}); "
                                           f"rerun the stage to recompute it")
                elif path.stat().st_size != meta["bytes"]:
                    report.problems.append(f"{path}: {path.stat().st_size} bytes, stage {name!r} wrote "
                                           f"{meta['bytes']}; rerun the stage to recompute it")
                elif check_hashes and sha256_file(path) != meta["sha256"]:
                    report.problems.append(f"{path}: content changed since stage {name!r} wrote it (sha256 "
                                           f"differs); rerun the stage to recompute it")


def _check_captures(dataset: Dataset, report: ValidationReport) -> None:
    manifest = dataset.manifest
    for episode in manifest.episodes:
        path = dataset.path(episode.file)
        if not path.is_file():
            report.problems.append(f"{path}: listed in the manifest as episode {episode.id!r} but missing; "
                                   "finish the capture (see `njf status`)")
            continue
        try:
            with EpisodeReader(path) as reader:
                info = reader.info
                expected = {
                    "episode id": (info.episode_id, episode.id),
                    "phase": (info.phase, episode.phase),
                    "observations": (info.observations, episode.observations),
                    "cameras": (sorted(info.camera_ids), sorted(manifest.camera_ids)),
                    "command names": (info.command_names, manifest.robot.command_names),
                }
                for what, (found, wanted) in expected.items():
                    if found != wanted:
                        report.problems.append(f"{path}: {what} {found!r} disagree with the manifest's {wanted!r}")
                for camera in manifest.cameras:
                    cam = info.cameras.get(camera.id)
                    if cam is not None and (cam.width, cam.height) != (camera.width, camera.height):
                        report.problems.append(f"{path}: camera {camera.id} is {cam.width}x{cam.height}, the "
                                               f"manifest says {camera.width}x{camera.height}")
                for _ in reader.observations():
                    report.checked["observations"] += 1
            report.checked["episodes"] += 1
        except NjfError as e:
            report.problems.append(str(e))
