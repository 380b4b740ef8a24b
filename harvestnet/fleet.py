"""A fleet written once: the topology's `robots:` list and `{robot}` templates, expanded before validation.

    robots: [robot-1, robot-2]
    hosts:
      "{robot}": {}                                        # one host per robot
      cloud: {}
    stages:
      source-{robot}:                                      # source-robot-1, source-robot-2
        host: "{robot}"
        params: {seed: "{robot_index}"}                    # 0, 1: each robot its own stream
        inputs: {progress: sampler-{robot}.decisions}      # the same robot's sampler
      annotator:
        host: cloud
        inputs: {items: uploader-{robot}.items}            # every robot's uploader: a list

A host or stage whose name holds `{robot}` becomes one per robot, with `{robot}` and `{robot_index}`
replaced in every string in it. In a stage without `{robot}` in its name, an input that holds it
lists every robot's. An entry written out under an expanded name (`source-robot-2: {params: ...}`,
or `--set stages.source-robot-2.params.seed=7`) refines that robot's copy, key by key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from harvestnet.bus import keys

ROBOT, INDEX = "{robot}", "{robot_index}"

Error = Callable[[tuple, str], Exception]


def expand(data: dict, lines: dict, error: Error) -> None:
    """Expand `data` (the topology as plain values) in place; `lines` gains the copies' lines."""
    robots = data.get("robots")
    if robots is None:
        for section in ("hosts", "stages"):
            for name in _mapping(data, section):
                if ROBOT in str(name):
                    raise error(
                        (section, name),
                        f"{ROBOT} in a name needs a top-level `robots:` list of robot names",
                    )
        return
    if not isinstance(robots, list) or not robots:
        raise error(("robots",), "should be a non-empty list of robot names")
    for i, robot in enumerate(robots):
        if not keys.is_name(robot):
            raise error(("robots", i), "a robot name may hold only letters, digits, '_' and '-'")
        if robot in robots[:i]:
            raise error(("robots", i), f"robot {robot!r} is listed twice")
    for section in ("hosts", "stages"):
        entries = _mapping(data, section)
        out: dict[str, Any] = {}
        for name, body in entries.items():
            if ROBOT not in str(name):
                if section == "stages":
                    _expand_inputs(body, name, robots, error)
                out[name] = _merge(out[name], body) if name in out else body
                continue
            for i, robot in enumerate(robots):
                copy = name.replace(ROBOT, robot)
                if copy in entries and list(entries).index(copy) < list(entries).index(name):
                    raise error(
                        (section, copy),
                        f"refines {name}'s copy for {robot}, so it must come after {name}",
                    )
                out[copy] = _fill(body, robot, i)
                _copy_lines(lines, (section, name), (section, copy))
        if entries:
            data[section] = out


def expand_names(names: list[str], robots: list[str] | None) -> list[str]:
    """Stage names as they are once expanded (an attach file's list, say)."""
    out = []
    for n in names:
        out += [n.replace(ROBOT, r) for r in robots] if robots and ROBOT in n else [n]
    return out


def _mapping(data: dict, section: str) -> dict:
    value = data.get(section)
    return value if isinstance(value, dict) else {}


def _fill(value: Any, robot: str, index: int) -> Any:
    if isinstance(value, dict):
        return {_fill(k, robot, index): _fill(v, robot, index) for k, v in value.items()}
    if isinstance(value, list):
        return [_fill(v, robot, index) for v in value]
    if isinstance(value, str):
        if value == INDEX:  # a whole value: the number itself (a seed), not its text
            return index
        return value.replace(ROBOT, robot).replace(INDEX, str(index))
    return value


def _expand_inputs(body: Any, name: str, robots: list[str], error: Error) -> None:
    """In a stage that is not one per robot, an input naming a per-robot source means every robot's."""
    if not isinstance(body, dict):
        return
    inputs = body.get("inputs")
    for port, refs in inputs.items() if isinstance(inputs, dict) else ():
        ref_list = refs if isinstance(refs, list) else [refs]
        if not any(ROBOT in str(r) for r in ref_list):
            continue
        inputs[port] = (
            [str(r).replace(ROBOT, robot) for r in ref_list for robot in robots]
            if all(isinstance(r, str) for r in ref_list)
            else refs
        )
    for field, value in body.items():
        if field != "inputs" and ROBOT in repr(value):
            raise error(
                ("stages", name, field),
                f"{ROBOT} is filled in only in a stage whose name holds it "
                f"(e.g. {name}-{ROBOT}) and in inputs",
            )


def _merge(base: Any, extra: Any) -> Any:
    """`extra` over `base`, mapping by mapping; anything else is replaced."""
    if isinstance(base, dict) and isinstance(extra, dict):
        return {**base, **{k: _merge(base[k], v) if k in base else v for k, v in extra.items()}}
    return extra


def _copy_lines(lines: dict, src: tuple, dst: tuple) -> None:
    for path, where in list(lines.items()):
        if path[: len(src)] == src:
            lines.setdefault(dst + path[len(src) :], where)
