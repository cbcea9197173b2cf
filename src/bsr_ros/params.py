"""Declare a node's parameters from :class:`bsr_model.config.Param` specs and validate them.

Every node calls :func:`declare_and_validate` once, in its constructor, with all the specs it
uses (its own plus, if it needs the model, :data:`bsr_model.params.MODEL_PARAMS`)::

    values = declare_and_validate(self, SIM_PARAMS + MODEL_PARAMS)
    model = ModelParams.from_flat(values)

It

1. reads the node's parameter overrides (``--params-file`` sections ``/**`` and
   ``/<ns>/<node>`` or ``/**/<node>``, ``-p name:=value``, ``parameter_overrides=``),
2. refuses any override that is neither a spec, nor one of ROS's own parameters
   (``use_sim_time``, ...), nor a *shared* parameter that belongs in ``/**`` for other nodes
   (:func:`shared_params`: the model, limits, thruster geometry, camera and marker),
3. validates the values with :func:`bsr_model.config.validate` (type, range, choices,
   length; defaults filled; a missing required value refused),
4. declares every spec as a read-only ROS parameter with a ``ParameterDescriptor``
   (description, ``FloatingPointRange`` / ``IntegerRange`` where the spec has bounds) holding
   the validated value (an integer written for a float parameter is declared as a double),
5. returns the validated values (lists as tuples).

Anything wrong raises :class:`bsr_model.config.ConfigError` naming the key;
:func:`bsr_ros.node_main.run` turns it into one line on stderr and exit status 2.

One trap is also caught: ``rcl`` applies a section written as a bare node name
(``simulator:``) only to a node in the root namespace, so in ``/bsr`` it is silently ignored.
:func:`check_params_files` refuses such a section for the node being configured and says to
write ``/**/simulator:`` (any namespace) or ``/bsr/simulator:`` instead.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from bsr_model.config import ConfigError, Param, validate
from bsr_model.params import MODEL_PARAMS
from bsr_thrusters.geometry import THRUSTER_PARAMS

__all__ = [
    "ROS_OWN_PARAMS",
    "SHARED_PARAMS",
    "check_params_files",
    "declare_and_validate",
    "params_files_from_args",
    "shared_params",
]

#: Parameters that ``/**`` carries for several nodes; a node that does not use one ignores it
#: (a node that lists one among its specs validates it). Any other unknown key is refused.
#: The camera's ``camera.*`` and ``marker.*`` (sim renderer and localization) are added by
#: :func:`shared_params` when :mod:`bsr_localization` imports.
SHARED_PARAMS: tuple[Param, ...] = MODEL_PARAMS + THRUSTER_PARAMS


@functools.cache
def shared_params() -> tuple[Param, ...]:
    """:data:`SHARED_PARAMS` plus the camera and marker specs (imported on first use)."""
    extra: tuple[Param, ...] = ()
    try:
        from bsr_localization.camera import CAMERA_PARAMS
        from bsr_localization.detection import MARKER_PARAMS
    except ImportError:  # no OpenCV: nobody can use the camera parameters anyway
        pass
    else:
        extra = tuple(CAMERA_PARAMS) + tuple(MARKER_PARAMS)
    return SHARED_PARAMS + extra

#: Parameter names (and ``prefix.`` families) that rclpy itself declares or reads.
ROS_OWN_PARAMS: tuple[str, ...] = ("use_sim_time", "start_type_description_service",
                                   "qos_overrides.")


def _is_ros_own(name: str) -> bool:
    return any(name.startswith(p) if p.endswith(".") else name == p for p in ROS_OWN_PARAMS)


def params_files_from_args(argv: Sequence[str]) -> list[str]:
    """The ``--params-file FILE`` arguments inside the ``--ros-args`` parts of ``argv``."""
    files: list[str] = []
    in_ros = False
    it = iter(argv)
    for a in it:
        if a == "--ros-args":
            in_ros = True
        elif a == "--":
            in_ros = False
        elif in_ros and a == "--params-file":
            nxt = next(it, None)
            if nxt is not None:
                files.append(nxt)
    return files


def check_params_files(files: Sequence[str | Path], node_name: str, namespace: str) -> None:
    """Refuse a bare ``<node_name>:`` section that ROS would ignore in ``namespace``.

    Raises
    ------
    ConfigError
        If a file has a section named exactly ``node_name`` while the node runs outside
        the root namespace.
    """
    if namespace in ("", "/"):
        return
    for f in files:
        try:
            doc = yaml.safe_load(Path(f).read_text())
        except (OSError, yaml.YAMLError):
            continue  # rcl already parsed it; nothing more to say here
        if isinstance(doc, Mapping) and node_name in doc:
            ns = namespace.rstrip("/")
            raise ConfigError(
                f"parameter file '{f}': section '{node_name}:' is ignored by ROS for a node in "
                f"namespace '{namespace}'; name it '/**/{node_name}:' or '{ns}/{node_name}:'"
            )


def _overrides(node: Any) -> dict[str, Any]:
    """The node's parameter overrides, name -> Python value."""
    # rclpy keeps params-file, command-line and constructor overrides in this mapping
    # (public API has no accessor; nodes may also have auto-declared them).
    raw = dict(getattr(node, "_parameter_overrides", {}) or {})
    out = {name: p.value for name, p in raw.items()}
    for name in node.list_parameters([], 0).names:
        if name not in out and not _is_ros_own(name):
            out[name] = node.get_parameter(name).value
    return out


def _descriptor(p: Param) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    desc = p.description
    if p.choices:
        desc += f" (one of: {', '.join(p.choices)})"
    if p.length is not None:
        desc += f" ({p.length} elements)"
    if p.kind in ("float_list",) and (p.lo is not None or p.hi is not None):
        desc += f" (each in [{p.lo}, {p.hi}])"
    d = ParameterDescriptor(description=desc, read_only=True)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.kind == "float" and (p.lo is not None or p.hi is not None):
        lo = p.lo if p.lo is not None else -sys.float_info.max
        hi = p.hi if p.hi is not None else sys.float_info.max
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                     step=0.0)]
    elif p.kind == "int" and (p.lo is not None or p.hi is not None):
        lo = math.ceil(p.lo) if p.lo is not None else -(2**63)
        hi = math.floor(p.hi) if p.hi is not None else 2**63 - 1
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def _ros_value(p: Param, v: Any) -> Any:
    if p.kind == "float_list":
        return [float(x) for x in v]
    if p.kind == "str_list":
        return [str(x) for x in v]
    if p.kind == "float":
        return float(v)
    return v


def declare_and_validate(
    node: Any,
    specs: Sequence[Param],
    where: str = "",
    *,
    shared: Sequence[Param] | None = None,
    argv: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Declare ``specs`` on ``node``, validate the overrides, refuse unknown ones.

    Parameters
    ----------
    node : rclpy.node.Node
        The node (created with or without ``automatically_declare_parameters_from_overrides``).
    specs : sequence of Param
        Every parameter the node uses (names unique).
    where : str
        Context prefixed to error messages (the node name is added by
        :func:`bsr_ros.node_main.run`, so leave it empty there).
    shared : sequence of Param, optional
        Parameters tolerated without being declared, because ``/**`` gives them to every
        node (default :func:`shared_params`: model, limits, thrusters, camera, marker).
    argv : sequence of str, optional
        Command line whose ``--params-file`` arguments are checked with
        :func:`check_params_files` (default ``sys.argv``).

    Returns
    -------
    dict
        Every spec name mapped to its validated value.

    Raises
    ------
    ConfigError
        Unknown, mistyped, out-of-range or missing parameter (named), or an ignored section.
    """
    names = [p.name for p in specs]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"parameter specs declared twice: {dup}")
    tag = f"{where}: " if where else ""
    check_params_files(params_files_from_args(sys.argv if argv is None else argv),
                       node.get_name(), node.get_namespace())

    overrides = _overrides(node)
    mine = set(names)
    tolerated = {p.name for p in (shared_params() if shared is None else shared)}
    unknown = sorted(k for k in overrides
                     if k not in mine and k not in tolerated and not _is_ros_own(k))
    if unknown:
        listed = ", ".join(f"'{k}'" for k in unknown)
        plural = "s" if len(unknown) > 1 else ""
        raise ConfigError(f"{tag}unknown parameter{plural} {listed}")
    values = validate(specs, {k: v for k, v in overrides.items() if k in mine}, where=where)

    for p in specs:
        if node.has_parameter(p.name):  # auto-declared from an override
            node.undeclare_parameter(p.name)
        node.declare_parameter(p.name, _ros_value(p, values[p.name]), _descriptor(p),
                               ignore_override=True)
    return values
