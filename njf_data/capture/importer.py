"""`njf capture import`: turn a recording made by another tool into an njf capture.

A recording (a ROS 2 bag in MCAP, or a Foxglove-schema MCAP) is a set of free-running
streams. A topic mapping (:mod:`njf_data.capture.mapping`) says which streams are which
camera and command; this module cuts the streams into the protocol's settled
observations and writes each recording as one robot episode in njf's own format, so
every later stage reads it like a capture.

Cutting, in two passes over the file:

1. **plan** (:func:`plan_recording`): read every mapped topic's timestamps, find the
   settled states (each message of the mapping's settled topic, or each command change
   plus the settle time), and match each camera stream's nearest frame within the
   tolerance. A settled state without a frame on every stream is dropped and counted;
   frames no settled state uses are counted per camera. Nothing is silently lost: the
   counts go to the stage record and the command's report.
2. **write** (:func:`compute_import_unit`): stream the file again and write the matched
   frames observation by observation, so memory stays flat.

The stage is the dataset's ``capture`` stage (later stages read it under that name),
declared here with its own units and parameters.
"""

from __future__ import annotations

import bisect
import shutil
from collections.abc import Mapping as MappingType, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from njf_data import __version__
from njf_data.capture.mapping import CameraTopics, Mapping, parse_mapping
from njf_data.capture.messages import CAMERA_INFO, COMMANDS, IMAGES, is_settled_event, iter_indexed, open_recording, \
    schema_kind, stamp_ns, to_camera_info, to_command, to_depth_mm, to_rgb
from njf_data.capture.stage import CAPTURE, _check_same_capture
from njf_data.capture.types import CameraInfo
from njf_data.capture.writer import EpisodeWriter
from njf_data.dataset import CameraSpec, Dataset, EpisodeSpec, Manifest, RobotSpec, episode_file
from njf_data.errors import NjfError
from njf_data.jsonio import sha256_file
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, run_stage

MAX_REASONS = 20  # dropped settled states listed one by one in the report; the rest are counted


@dataclass
class Plan:
    """What one recording becomes: the observations, and what could not be matched."""

    recording: str
    cameras: list[CameraInfo]
    observations: list[dict]  # per observation: timestamp_ns, command, and (topic, index) per stream
    settled_states: int
    dropped: list[str] = field(default_factory=list)  # why each dropped settled state was dropped
    frames: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)  # camera -> stream -> counts

    def report(self) -> dict:
        return {"recording": self.recording, "observations": len(self.observations),
                "settled_states": self.settled_states, "dropped_states": len(self.dropped),
                "dropped_reasons": self.dropped[:MAX_REASONS], "frames": self.frames}


def _read_streams(path: Path, mapping: Mapping) -> tuple[dict[str, list[tuple[int, int]]], dict[str, str],
                                                         dict[str, dict[int, Any]]]:
    """Per mapped topic: (timestamp ns, message index) sorted by time, the schema kind, and
    the decoded content of the small topics (commands, camera info) by message index."""
    with open(path, "rb") as f:
        reader = open_recording(f)
        try:
            summary = reader.get_summary()
        except Exception as e:  # noqa: BLE001 - any failure here means the file is not a readable MCAP
            raise NjfError(f"{path} is not a readable MCAP file ({type(e).__name__}: {e}); give a ROS 2 bag "
                           "in MCAP (ros2 bag record -s mcap) or a Foxglove MCAP") from None
        if summary is None:
            raise NjfError(f"{path} has no MCAP summary; reindex it with `mcap recover` first")
        kinds = {c.topic: schema_kind(summary.schemas[c.schema_id].name) if c.schema_id in summary.schemas else ""
                 for c in summary.channels.values()}
        _check_topics(path, mapping, kinds)
        stamps: dict[str, list[tuple[int, int]]] = {t: [] for t in mapping.topics()}
        content: dict[str, dict[int, Any]] = {t: {} for t in mapping.topics()}
        small = {mapping.command_topic} | ({mapping.settled_topic} if mapping.settled_topic else set()) | \
            {c.camera_info for c in mapping.cameras if c.camera_info}

        def decode(topic: str, index: int) -> bool:
            return mapping.clock == "header" or topic in small

        try:
            for topic, index, log_time, decoded in iter_indexed(reader, mapping.topics(), decode):
                kind = kinds[topic]
                if decoded is None:
                    stamps[topic].append((log_time, index))
                    continue
                if topic == mapping.settled_topic and not is_settled_event(kind, decoded):
                    continue
                stamps[topic].append((stamp_ns(decoded, log_time, mapping.clock), index))
                if topic == mapping.command_topic:
                    content[topic][index] = to_command(kind, decoded, mapping.channels, mapping.command_field, topic)
                elif topic in small and topic != mapping.settled_topic:
                    content[topic][index] = decoded
        except NjfError:
            raise
        except Exception as e:  # noqa: BLE001 - CRC, decompression and CDR errors all mean a damaged file
            raise NjfError(f"{path} could not be decoded ({type(e).__name__}: {e}); the recording is damaged "
                           "or its schemas are not ros2msg/protobuf") from None
    for entries in stamps.values():
        entries.sort()  # header stamps need not follow log time
    return stamps, kinds, content


def _check_topics(path: Path, mapping: Mapping, kinds: dict[str, str]) -> None:
    """Every mapped topic must exist and have a schema this importer reads."""
    wanted = [(mapping.command_topic, "commands.topic", COMMANDS)]
    if mapping.settled_topic:
        wanted.append((mapping.settled_topic, "steps.settled_topic", None))
    for c in mapping.cameras:
        wanted += [(c.color, f"camera {c.camera_id} color", IMAGES), (c.depth, f"camera {c.camera_id} depth", IMAGES)]
        if c.camera_info:
            wanted.append((c.camera_info, f"camera {c.camera_id} camera_info", CAMERA_INFO))
    for topic, role, accepted in wanted:
        if topic not in kinds:
            listing = ", ".join(sorted(kinds)[:12]) + (" ..." if len(kinds) > 12 else "")
            raise NjfError(f"{path} has no topic {topic} (the mapping's {role}); its topics are: {listing}")
        if accepted is not None and kinds[topic] not in accepted:
            raise NjfError(f"{path}: topic {topic} (the mapping's {role}) is {kinds[topic] or 'schemaless'}, "
                           f"expected one of {', '.join(sorted(accepted))}")


def _settled_states(mapping: Mapping, stamps: dict[str, list[tuple[int, int]]], commands: dict[int, np.ndarray],
                    dropped: list[str]) -> list[tuple[int, int, int, np.ndarray]]:
    """Each settled state as (instant, window start, window end, command); times in ns."""
    command_entries = stamps[mapping.command_topic]
    command_times = [t for t, _ in command_entries]
    tol = mapping.tolerance_ns
    states = []
    if mapping.settled_topic is not None:
        for instant, _ in stamps[mapping.settled_topic]:
            i = bisect.bisect_right(command_times, instant + tol) - 1
            if i < 0:
                dropped.append(f"settled at {instant} ns before any command on {mapping.command_topic}")
                continue
            states.append((instant, instant - tol, instant + tol, commands[command_entries[i][1]]))
        return states
    values = [commands[index] for _, index in command_entries]
    changes = [i for i in range(len(values))
               if i == 0 or np.any(np.abs(values[i] - values[i - 1]) > mapping.min_change)]
    settle_ns = int(round(mapping.settle_time_s * 1e9))
    for n, i in enumerate(changes):
        instant = command_times[i] + settle_ns
        next_change = command_times[changes[n + 1]] if n + 1 < len(changes) else None
        if next_change is not None and next_change <= instant:
            dropped.append(f"command at {command_times[i]} ns changed again before it settled "
                           f"({mapping.settle_time_s} s)")
            continue
        # A frame after the next command was sent no longer shows this settled state.
        end = instant + tol if next_change is None else min(instant + tol, next_change - 1)
        states.append((instant, instant, end, values[i]))
    return states


def _nearest(entries: list[tuple[int, int]], instant: int, start: int, end: int, used: set[int]) -> int | None:
    """Position in ``entries`` of the unused time in [start, end] nearest ``instant``, or None."""
    lo = bisect.bisect_left(entries, (start, -1))
    hi = bisect.bisect_right(entries, (end, float("inf")))
    candidates = [k for k in range(lo, hi) if entries[k][1] not in used]
    return min(candidates, key=lambda k: abs(entries[k][0] - instant)) if candidates else None


def _camera_infos(path: Path, mapping: Mapping, kinds: dict[str, str],
                  content: dict[str, dict[int, Any]]) -> list[CameraInfo]:
    cameras = []
    for c in mapping.cameras:
        if c.camera_info is None:
            first = _first_color_frame(path, c.color, kinds[c.color])
            cameras.append(CameraInfo(c.camera_id, first.shape[1], first.shape[0], c.K, np.zeros(5)))
            continue
        infos = [to_camera_info(kinds[c.camera_info], m, c.camera_id, c.camera_info)
                 for m in content[c.camera_info].values()]
        if not infos:
            raise NjfError(f"{path}: topic {c.camera_info} (camera {c.camera_id}) has no messages")
        if any(not i.same_as(infos[0]) for i in infos):
            raise NjfError(f"{path}: the intrinsics on {c.camera_info} change during the recording; njf needs "
                           "fixed intrinsics per camera: split the recording or fix the camera's settings")
        cameras.append(infos[0])
    return cameras


def _first_color_frame(path: Path, topic: str, kind: str) -> np.ndarray:
    with open(path, "rb") as f:
        for _, _, _, decoded in iter_indexed(open_recording(f), [topic]):
            return to_rgb(kind, decoded, topic)
    raise NjfError(f"{path}: topic {topic} has no messages")


def plan_recording(path: Path | str, mapping: Mapping) -> Plan:
    """Find the settled observations of ``path`` and match every camera stream to them."""
    path = Path(path)
    if not path.is_file():
        raise NjfError(f"recording {path} does not exist; check the path")
    stamps, kinds, content = _read_streams(path, mapping)
    dropped: list[str] = []
    states = _settled_states(mapping, stamps, content[mapping.command_topic], dropped)
    cameras = _camera_infos(path, mapping, kinds, content)
    streams = [(c.camera_id, name, topic) for c in mapping.cameras for name, topic in c.streams().items()]
    used: dict[str, set[int]] = {topic: set() for _, _, topic in streams}
    first_color = mapping.cameras[0].color
    observations = []
    for instant, start, end, command in states:
        picks, missing = {}, []
        for camera_id, name, topic in streams:
            k = _nearest(stamps[topic], instant, start, end, used[topic])
            if k is None:
                missing.append(f"{camera_id} {name}")
            else:
                picks[topic] = stamps[topic][k]
        if missing:
            dropped.append(f"settled at {instant} ns: no {', '.join(missing)} frame within {mapping.tolerance_s} s")
            continue
        # The observation's time is its first camera's colour frame: what the camera saw, when.
        timestamp = picks[first_color][0]
        if observations and timestamp <= observations[-1]["timestamp_ns"]:
            dropped.append(f"settled at {instant} ns: its frames are not later than the previous observation's")
            continue
        for topic, (_, index) in picks.items():
            used[topic].add(index)
        observations.append({"timestamp_ns": timestamp, "command": command,
                             "messages": {topic: index for topic, (_, index) in picks.items()}})
    frames: dict[str, dict[str, dict[str, int]]] = {}
    for camera_id, name, topic in streams:
        total, matched = len(stamps[topic]), len(used[topic])
        frames.setdefault(camera_id, {})[name] = {"total": total, "matched": matched, "unmatched": total - matched}
    if len(observations) < 2:
        raise NjfError(f"{path}: only {len(observations)} of {len(states)} settled states have a frame on every "
                       f"camera stream within {mapping.tolerance_s} s ({'; '.join(dropped[:2]) or 'none found'}); "
                       "check the mapping's topics, tolerance_s and steps")
    return Plan(str(path), cameras, observations, len(states), dropped, frames)


# ---------------------------------------------------------------------------- the stage


def import_units(dataset: Dataset, params: MappingType[str, Any]) -> list[str]:
    return [f"episode-{i:04d}" for i in range(len(params["recordings"]))]


def _frame(camera: CameraTopics, info: CameraInfo, kinds: dict[str, str], messages: dict[str, Any]) -> tuple:
    rgb = to_rgb(kinds[camera.color], messages[camera.color], camera.color)
    depth = to_depth_mm(kinds[camera.depth], messages[camera.depth], camera.depth, camera.depth_scale_m)
    for what, topic, image in (("colour", camera.color, rgb), ("depth", camera.depth, depth)):
        if image.shape[:2] != (info.height, info.width):
            raise NjfError(f"{topic}: a {what} frame is {image.shape[1]}x{image.shape[0]}, camera {camera.camera_id} "
                           f"is {info.width}x{info.height}; map depth registered to colour "
                           "(e.g. aligned_depth_to_color) and its camera info")
    return rgb, depth


def _complete(plan: Plan, pending: dict[int, dict[str, Any]], n: int) -> bool:
    return n < len(plan.observations) and len(pending.get(n, ())) == len(plan.observations[n]["messages"])


def compute_import_unit(ctx: UnitContext) -> dict:
    """Write one recording as one robot episode: the planned observations, in order."""
    index = int(ctx.unit.split("-")[1])
    path = Path(ctx.params["recordings"][index])
    if not path.is_file() or sha256_file(path) != ctx.params["recording_sha256"][index]:
        raise NjfError(f"{path} is missing or changed since it was imported; import it into a new dataset")
    mapping = parse_mapping(ctx.params["mapping"], "the recorded mapping")
    plan = plan_recording(path, mapping)
    wanted = {(topic, i): n for n, o in enumerate(plan.observations) for topic, i in o["messages"].items()}
    by_id = {c.camera_id: c for c in mapping.cameras}
    infos = {c.camera_id: c for c in plan.cameras}
    pending: dict[int, dict[str, Any]] = {}
    with open(path, "rb") as f:
        reader = open_recording(f)
        summary = reader.get_summary()
        kinds = {c.topic: schema_kind(summary.schemas[c.schema_id].name) for c in summary.channels.values()
                 if c.schema_id in summary.schemas}
        with EpisodeWriter(ctx.output(episode_file(index)), episode_id=ctx.unit, phase="robot",
                           command_names=[c.name for c in mapping.channels], cameras=plan.cameras,
                           png_compression=ctx.params.get("png_compression", 1)) as writer:
            messages = iter_indexed(reader, mapping.topics(), lambda topic, i: (topic, i) in wanted)
            for topic, i, _, decoded in messages:
                if decoded is None:
                    continue
                pending.setdefault(wanted[(topic, i)], {})[topic] = decoded
                # Write every observation that is complete, in order; the rest wait in memory.
                while _complete(plan, pending, writer.observations):
                    n = writer.observations
                    got = pending.pop(n)
                    images = {cid: _frame(by_id[cid], infos[cid], kinds, got) for cid in by_id}
                    writer.write_observation(plan.observations[n]["timestamp_ns"], plan.observations[n]["command"],
                                             images)
            if writer.observations != len(plan.observations):
                raise NjfError(f"{path}: wrote {writer.observations} of {len(plan.observations)} planned "
                               "observations; the file changed while it was read")
    return plan.report()


IMPORT = Stage(CAPTURE.name, CAPTURE.version, (), import_units, compute_import_unit,
               "robot episodes imported from recordings made by other tools", "njf capture import")


def run_import(root: Path | str, recordings: Sequence[Path | str], mapping_document: dict, *, mapping_source: str,
               name: str | None = None, command_line: str = "", force: bool = False, workers: int = 1,
               progress: Progress | None = None) -> tuple[Dataset, RunResult, list[dict]]:
    """Import each recording as one robot episode of the dataset at ``root``.

    Everything that can be checked before writing is checked first (the mapping, every
    topic, the cutting into observations), so a bad mapping leaves nothing behind; a
    dataset this call created is removed again if the import fails.
    Returns the dataset, the stage result and each recording's plan report.
    """
    root = Path(root)
    mapping = parse_mapping(mapping_document, mapping_source)
    if not recordings:
        raise NjfError("give at least one recording to import")
    paths = [Path(r).resolve() for r in recordings]
    plans = [plan_recording(p, mapping) for p in paths]
    for plan in plans[1:]:
        if any(not a.same_as(b) for a, b in zip(plan.cameras, plans[0].cameras)):
            raise NjfError(f"{plan.recording}: its camera intrinsics differ from {plans[0].recording}'s; import "
                           "recordings of different camera settings into different datasets")
    manifest = Manifest(
        name=name or root.name,
        robot=RobotSpec(mapping.robot_name, mapping.robot_source, mapping.channels),
        cameras=tuple(CameraSpec(c.camera_id, c.width, c.height) for c in plans[0].cameras),
        episodes=tuple(EpisodeSpec(f"episode-{i:04d}", episode_file(i), "robot", len(plan.observations))
                       for i, plan in enumerate(plans)),
        world_frame="board",
        provenance={"created_by": f"njf {__version__}", "command": command_line,
                    "imported_from": [str(p) for p in paths]},
    )
    params = {"importer": "mcap", "recordings": [str(p) for p in paths],
              "recording_sha256": [sha256_file(p) for p in paths], "mapping": mapping.document}
    created = not (root / "njf-dataset.json").exists()
    if created:
        if root.exists() and any(root.iterdir()):
            raise NjfError(f"{root} exists and is not empty; import into a new path")
        dataset = Dataset.create(root, manifest)
    else:
        dataset = Dataset.open(root)
        _check_same_capture(dataset, manifest)
    try:
        result = run_stage(dataset, IMPORT, params, force=force, workers=workers, progress=progress)
    except Exception:
        if created:
            shutil.rmtree(root, ignore_errors=True)  # ours alone: it did not exist or was empty
        raise
    return dataset, result, [plan.report() for plan in plans]
