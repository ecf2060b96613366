"""``occsim info``: what a dataset holds, counted from its data, and where it came from."""

from __future__ import annotations

import os

import numpy as np

from occsim import storage
from occsim.config import TIMING
from occsim.datasets.arrow import flat_numpy
from occsim.datasets.manifest import Manifest
from occsim.datasets.output import parquet_file, reading, shard_files, verify_shard
from occsim.errors import OccsimError
from occsim.types import MapKind, ObjectType


def _tally_codes(files: list[str], column: str, names: dict[int, str]) -> tuple[int, dict[str, int]]:
    counts = np.zeros(max(names) + 1, np.int64)
    for file in files:
        parquet = parquet_file(file)
        for group in range(parquet.num_row_groups):
            with reading(file):
                codes, _ = flat_numpy(parquet.read_row_group(group, columns=[column]).column(0))
            counts += np.bincount(codes.astype(np.int64), minlength=len(counts))[: len(counts)]
    return int(counts.sum()), {name: int(counts[code]) for code, name in names.items()}


def dataset_info(path: str | os.PathLike, verify: bool = False) -> dict:
    """Facts about a dataset: its kind, schema version, counts (from the data) and provenance.

    The shards are checked against the manifest: each is there, with the size and rows it records,
    and with ``verify`` the sha256 too. A scenes dataset's ``scenarios_with`` (lidar, camera tokens,
    unknown fields), ``skipped`` and ``bytes_in`` come from its manifest.

    Raises:
        OccsimError: the folder is not a dataset, or a shard is missing, damaged or not the one
            the manifest lists; the message names it.
    """
    path = storage.location(path)
    if not storage.is_dir(path):
        raise OccsimError(f"{path}: no such dataset folder")
    manifest = Manifest.read(path)
    files = shard_files(path)
    for file, entry in zip(files, manifest.shards):
        if verify:
            verify_shard(file)
        if manifest.kind == "synth":  # TFRecords, whose records only a read of the whole file counts
            continue
        rows = parquet_file(file).metadata.num_rows
        if rows != entry["rows"]:
            raise OccsimError(f"{file} holds {rows} rows where the manifest records {entry['rows']}: it was replaced")
    facts = {
        "kind": manifest.kind,
        "schema_version": manifest.schema_version,
        "occsim_version": manifest.occsim_version,
        "created": manifest.created,
        "shards": len(files),
        "bytes": sum(e["bytes"] for e in manifest.shards),
        "checked": _checked(manifest, verify),
    }
    if manifest.kind == "scenes":
        facts["scenarios"] = sum(e["rows"] for e in manifest.shards)
        facts["tracks"], facts["tracks_by_type"] = _tally_codes(
            files, "track_type", {t.value: t.name.lower() for t in ObjectType}
        )
        facts["map_features"], by_kind = _tally_codes(files, "map_kind", {k.value: k.name.lower() for k in MapKind})
        by_kind.pop("none")
        facts["map_features_by_kind"] = by_kind
        # counted by convert as it decoded them: counting them here would read every byte of the lidar
        facts["scenarios_with"] = manifest.counts.get("scenarios_with")
        facts["skipped"] = len(manifest.counts.get("skipped", []))
        facts["bytes_in"] = manifest.counts.get("bytes_in")
    elif manifest.kind == "samples":
        facts.update(_samples_counts(files, manifest.config.get("interest") == "single"))
    elif manifest.kind == "synth":
        facts["holds"] = "WOMD Scenario TFRecords of generated traffic (occsim synth), for occsim convert"
        facts["scenarios"], facts["tracks"] = manifest.counts["scenarios"], manifest.counts["tracks"]
    facts["config"] = manifest.config
    facts["inputs"] = manifest.inputs
    return facts


def _checked(manifest: Manifest, verify: bool) -> str:
    unrecorded = sum("sha256" not in e for e in manifest.shards)
    if not verify:
        what = "sizes" if manifest.kind == "synth" else "sizes and rows"
        return f"shard {what} (--verify checks every sha256)"
    if unrecorded:
        return f"sizes and rows; {unrecorded} shards have no sha256 to check (made before occsim recorded them)"
    return "sha256 of every shard"


def _samples_counts(files: list[str], single: bool) -> dict:
    """Samples, anchors, agents at t and labels, counted from the data (the ego, agent 0, left out of the agents).

    ``single``: the dataset has the paper's single occlusion of interest, whose share of samples
    hiding an agent, and samples without an occluder to choose, are counted too.
    """
    names = ["samples", "anchors", "occlusion_anchors", "occupied_anchors", "hidden_agents", "observed_agents"]
    names += ["occluded_targets", "labels_unmatched", "labels_far", "label_reach_m"]
    if single:
        names += ["interest_with_hidden", "without_interest_occluder"]
    counts = dict.fromkeys(names, 0)
    columns = ["anchor_is_occlusion", "anchor_agent", "hidden", "observed", "interest_occluder"]
    columns += ["interest_hidden", "labels_unmatched", "labels_far", "label_reach"]
    for file in files:
        parquet = parquet_file(file)
        for group in range(parquet.num_row_groups):
            with reading(file):
                table = parquet.read_row_group(group, columns=columns)
            counts["samples"] += table.num_rows
            occlusion, _ = flat_numpy(table.column("anchor_is_occlusion"))
            agent, _ = flat_numpy(table.column("anchor_agent"))
            counts["anchors"] += len(agent)
            counts["occlusion_anchors"] += int(occlusion.sum())
            counts["occupied_anchors"] += int((occlusion & (agent >= 0)).sum())
            for name in ("hidden", "observed"):
                values, (agents, _) = flat_numpy(table.column(name), 2)
                at_t = values.reshape(-1, TIMING.history_steps)[:, -1]
                first = np.concatenate([[0], np.cumsum(agents)[:-1]])  # each sample's ego row
                at_t[first] = False
                counts[f"{name}_agents"] += int(at_t.sum())
            interest_hidden = table.column("interest_hidden").to_numpy()
            unmatched = int(table.column("labels_unmatched").to_numpy().sum())
            counts["labels_unmatched"] += unmatched
            counts["labels_far"] += int(table.column("labels_far").to_numpy().sum())
            reach = table.column("label_reach").to_numpy()
            counts["label_reach_m"] = round(max(counts["label_reach_m"], float(reach.max(initial=0.0))), 3)
            counts["occluded_targets"] += int(interest_hidden.sum()) - unmatched
            if single:
                counts["interest_with_hidden"] += int((interest_hidden > 0).sum())
                counts["without_interest_occluder"] += int((table.column("interest_occluder").to_numpy() < 0).sum())
    return counts


def scenario_ids(path: str | os.PathLike) -> list[str]:
    """Every scenario id in a dataset, in order."""
    ids: list[str] = []
    for file in shard_files(path):
        with reading(file):
            ids.extend(parquet_file(file).read(columns=["scenario_id"]).column(0).to_pylist())
    return list(dict.fromkeys(ids))


def format_info(facts: dict) -> str:
    """A readable table of :func:`dataset_info`'s facts."""
    skip = {"config", "inputs"}
    width = max(len(k) for k in facts)
    lines = []
    for key, value in facts.items():
        if key in skip:
            continue
        if isinstance(value, dict):
            lines.append(f"{key:<{width}}  " + ", ".join(f"{k} {v}" for k, v in value.items()))
        else:
            lines.append(f"{key:<{width}}  {value}")
    lines.append(f"{'config':<{width}}  " + ", ".join(f"{k}={v}" for k, v in facts["config"].items()))
    for entry in facts["inputs"]:
        # a samples dataset's first input names the scenes dataset, the others its shards
        where = entry.get("path") or entry.get("scenes")
        lines.append(f"{'input':<{width}}  {where}" + (f" ({entry['bytes']} bytes)" if "bytes" in entry else ""))
    return "\n".join(lines)
