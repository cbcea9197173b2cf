"""Declarative, validated parameters shared by every component (ROS-free).

Each component lists its parameters as :class:`Param` entries. :func:`validate` turns a
flat mapping (dotted names, as ROS 2 flattens nested YAML) into checked values and refuses
missing, unknown, mistyped or out-of-range entries, naming the key. :func:`load_ros_params`
reads a ROS 2 parameter file (``node_name: ros__parameters: ...`` plus ``/**`` for shared
values) without rclpy, so the core and the nodes read the same files the same way.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "Param", "flatten", "load_ros_params", "validate"]


class ConfigError(ValueError):
    """A parameter file or value is wrong; the message names the key."""


@dataclass(frozen=True)
class Param:
    """One declared parameter.

    Parameters
    ----------
    name : str
        Dotted name, e.g. ``"model.b2"``.
    default : Any
        Default value; ``None`` makes the parameter required.
    description : str
        Meaning, with unit and frame where one applies.
    kind : {"float", "int", "bool", "str", "float_list", "str_list"}
        Expected type.
    lo, hi : float, optional
        Inclusive range for numbers (element-wise for lists).
    choices : tuple of str, optional
        Allowed values for strings.
    length : int, optional
        Required length of a list.
    """

    name: str
    default: Any
    description: str
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None

    def check(self, value: Any, where: str = "") -> Any:
        """Return ``value`` converted to this parameter's kind or raise :class:`ConfigError`."""
        tag = f"{where}: " if where else ""
        k = self.kind
        if k == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{tag}parameter '{self.name}' must be a number, got {value!r}")
            value = float(value)
            self._range(value, tag)
        elif k == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{tag}parameter '{self.name}' must be an integer, got {value!r}")
            self._range(value, tag)
        elif k == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{tag}parameter '{self.name}' must be true/false, got {value!r}")
        elif k == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{tag}parameter '{self.name}' must be a string, got {value!r}")
            if self.choices is not None and value not in self.choices:
                raise ConfigError(
                    f"{tag}parameter '{self.name}' must be one of {list(self.choices)}, "
                    f"got {value!r}"
                )
        elif k in ("float_list", "str_list"):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{tag}parameter '{self.name}' must be a list, got {value!r}")
            if self.length is not None and len(value) != self.length:
                raise ConfigError(
                    f"{tag}parameter '{self.name}' must have {self.length} elements, "
                    f"got {len(value)}"
                )
            if k == "float_list":
                out = []
                for v in value:
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        raise ConfigError(
                            f"{tag}parameter '{self.name}' must be a list of numbers, got {value!r}"
                        )
                    self._range(float(v), tag)
                    out.append(float(v))
                value = tuple(out)
            else:
                if not all(isinstance(v, str) for v in value):
                    raise ConfigError(
                        f"{tag}parameter '{self.name}' must be a list of strings, got {value!r}"
                    )
                value = tuple(value)
        else:  # pragma: no cover - programming error
            raise TypeError(f"unknown parameter kind {k!r}")
        return value

    def _range(self, v: float, tag: str) -> None:
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{tag}parameter '{self.name}' must be finite, got {v!r}")
        if self.lo is not None and v < self.lo:
            raise ConfigError(f"{tag}parameter '{self.name}' = {v} is below its minimum {self.lo}")
        if self.hi is not None and v > self.hi:
            raise ConfigError(f"{tag}parameter '{self.name}' = {v} is above its maximum {self.hi}")


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested mappings to dotted keys, as ROS 2 does for parameter files."""
    out: dict[str, Any] = {}
    for key, val in tree.items():
        name = f"{prefix}{key}"
        if isinstance(val, Mapping):
            out.update(flatten(val, name + "."))
        else:
            out[name] = val
    return out


def validate(
    specs: Sequence[Param],
    values: Mapping[str, Any],
    where: str = "",
    allow_unknown: Iterable[str] = (),
) -> dict[str, Any]:
    """Check ``values`` against ``specs``; fill defaults; refuse unknown keys.

    Parameters
    ----------
    specs : sequence of Param
        The declared parameters.
    values : mapping
        Dotted name to value, e.g. from :func:`load_ros_params`.
    where : str
        Context for messages (file or node name).
    allow_unknown : iterable of str
        Key prefixes that belong to someone else and are ignored (e.g. ``"use_sim_time"``).

    Returns
    -------
    dict
        Every declared name mapped to its checked value.
    """
    by_name = {p.name: p for p in specs}
    allowed = tuple(allow_unknown)
    for key in values:
        if key not in by_name and not any(key == a or key.startswith(a + ".") for a in allowed):
            raise ConfigError(f"{where + ': ' if where else ''}unknown parameter '{key}'")
    out: dict[str, Any] = {}
    for p in specs:
        if p.name in values:
            out[p.name] = p.check(values[p.name], where)
        elif p.default is None:
            raise ConfigError(f"{where + ': ' if where else ''}missing parameter '{p.name}'")
        else:
            out[p.name] = p.check(p.default, where)
    return out


def load_ros_params(path: str | Path, node_name: str | None = None) -> dict[str, Any]:
    """Read a ROS 2 parameter file and return the flat parameters for one node.

    The ``/**`` section applies to every node; the section named ``node_name`` (with or
    without a leading namespace such as ``/bsr/``) overrides it. With ``node_name=None``
    only ``/**`` is returned.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid YAML, or lacks ``ros__parameters``.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"parameter file '{path}' does not exist")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameter file '{path}' is not valid YAML: {exc}") from exc
    if doc is None:
        doc = {}
    if not isinstance(doc, Mapping):
        raise ConfigError(f"parameter file '{path}' must be a mapping of node names")
    out: dict[str, Any] = {}
    sections = []
    for key, body in doc.items():
        bare = str(key).rsplit("/", 1)[-1]
        if key == "/**" or (node_name is not None and bare == node_name):
            if not isinstance(body, Mapping) or "ros__parameters" not in body:
                raise ConfigError(f"{path}: section '{key}' lacks 'ros__parameters'")
            params = body["ros__parameters"] or {}
            if not isinstance(params, Mapping):
                raise ConfigError(f"{path}: section '{key}' ros__parameters must be a mapping")
            sections.append((0 if key == "/**" else 1, params))
    for _, params in sorted(sections, key=lambda s: s[0]):
        out.update(flatten(params))
    return out
