"""Zenoh key expressions, all derived from the topology: harvestnet/<pipeline>/<host>/<stage>/<port>."""

from __future__ import annotations

import re

ROOT = "harvestnet"
# A pipeline, host, robot, stage or sampler name: one key chunk (no wildcards or separators), and
# so also a safe folder name (no "/", no "..").
NAME = r"^[A-Za-z0-9_-]+$"


def is_name(value: object) -> bool:
    return isinstance(value, str) and re.fullmatch(NAME, value) is not None


ALIVE = "alive"  # liveliness token of a stage
HEARTBEAT = "heartbeat"  # periodic health and counters of a stage


def port_key(pipeline: str, host: str, stage: str, port: str) -> str:
    return f"{ROOT}/{pipeline}/{host}/{stage}/{port}"


def robot_key(key: str, robot: str) -> str:
    """The one robot's share of a per-robot port (Port.per_robot): e.g. its acks."""
    return f"{key}/{robot}"


def alive_key(pipeline: str, host: str, stage: str) -> str:
    return port_key(pipeline, host, stage, ALIVE)


def heartbeat_key(pipeline: str, host: str, stage: str) -> str:
    return port_key(pipeline, host, stage, HEARTBEAT)


def pipeline_wildcard(pipeline: str, port: str = "**") -> str:
    """Every stage's `port` in a pipeline, e.g. all liveliness tokens: pipeline_wildcard(p, ALIVE)."""
    return f"{ROOT}/{pipeline}/**" if port == "**" else f"{ROOT}/{pipeline}/*/*/{port}"


def parse(key: str) -> tuple[str, str, str, str]:
    """(pipeline, host, stage, port) of a key made by port_key."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT:
        raise ValueError(f"not a harvestnet stage key: {key!r}")
    return parts[1], parts[2], parts[3], parts[4]
