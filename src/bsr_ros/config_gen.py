"""Write the suite's ROS 2 parameter file from the parameters the nodes declare.

``python -m bsr_ros.config_gen [--drag literal] > config/sim.yaml``

Every node declares its parameters as :class:`bsr_model.config.Param` specs; this module lists
which specs each node declares and renders them, each with a comment giving its meaning, unit
and default, into one file: ``/**`` for what every node shares (the model, the limits, the
thruster geometry), then one section per node. A test checks that the committed
``config/sim.yaml`` is exactly what this writes, so the file can never drift from the code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from bsr_model.config import Param

__all__ = ["node_specs", "render"]


def node_specs(serial: bool = False) -> dict[str, tuple[Param, ...]]:
    """Specs per section (``/**`` first, then the nodes), as each node declares them."""
    from bsr_localization.camera import CAMERA_PARAMS
    from bsr_localization.detection import DETECTION_PARAMS, MARKER_PARAMS
    from bsr_localization.kalman import LOCALIZATION_PARAMS
    from bsr_localization.localization_node import LOCALIZATION_NODE_PARAMS
    from bsr_model.params import MODEL_PARAMS
    from bsr_mpc.backstepping import BACKSTEPPING_PARAMS
    from bsr_mpc.controller_node import CONTROLLER_NODE_PARAMS
    from bsr_mpc.mpc import MPC_PARAMS
    from bsr_mpc.trajectory_node import TRAJECTORY_NODE_PARAMS
    from bsr_sim.camera_render import RENDER_PARAMS
    from bsr_sim.sim_core import SIM_NODE_PARAMS, SIM_PARAMS
    from bsr_thrusters.allocation import ALLOCATION_PARAMS
    from bsr_thrusters.driver_node import DRIVER_PARAMS
    from bsr_thrusters.geometry import THRUSTER_PARAMS
    from bsr_thrusters.pwm import PWM_PARAMS
    from bsr_thrusters.serial_link import SERIAL_PARAMS

    return {
        "/**": MODEL_PARAMS + THRUSTER_PARAMS,
        "simulator": SIM_PARAMS + SIM_NODE_PARAMS + CAMERA_PARAMS + MARKER_PARAMS + RENDER_PARAMS,
        "localization": (LOCALIZATION_NODE_PARAMS + LOCALIZATION_PARAMS + CAMERA_PARAMS
                         + DETECTION_PARAMS + MARKER_PARAMS),
        "trajectory_publisher": TRAJECTORY_NODE_PARAMS,
        "controller": CONTROLLER_NODE_PARAMS + MPC_PARAMS + BACKSTEPPING_PARAMS,
        "thruster_driver": DRIVER_PARAMS + ALLOCATION_PARAMS + PWM_PARAMS
        + (SERIAL_PARAMS if serial else ()),
    }


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        r = repr(v)
        if "inf" in r or "nan" in r:
            return {"inf": ".inf", "-inf": "-.inf"}.get(r, ".nan")
        if "e" in r and "." not in r:  # YAML 1.1 (PyYAML) needs the dot: 1e-05 -> 1.0e-05
            mant, exp = r.split("e")
            return f"{mant}.0e{exp}"
        return r if ("." in r or "e" in r) else r + ".0"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        import yaml

        # quote whatever YAML would not read back as this very string ("0", "true", "a: b")
        plain_ok = v != "" and yaml.safe_load(v) == v and not any(c in v for c in "#'\"")
        return v if plain_ok else "'" + v.replace("'", "''") + "'"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    raise TypeError(f"cannot render {v!r}")


def _comment(p: Param) -> str:
    rng = ""
    if p.lo is not None or p.hi is not None:
        rng = f"; range [{p.lo if p.lo is not None else '-inf'}, "
        rng += f"{p.hi if p.hi is not None else 'inf'}]"
    if p.choices:
        rng = f"; one of {', '.join(p.choices)}"
    return f"# {p.description} (default {_yaml_value(p.default)}{rng})"


def _emit(node: Mapping[str, Any], indent: int, over: Mapping[str, Any],
          lines: list[str]) -> None:
    for key, val in node.items():
        pad = "  " * indent
        if isinstance(val, Param):
            lines.append(f"{pad}{_comment(val)}")
            lines.append(f"{pad}{key}: {_yaml_value(over.get(val.name, val.default))}")
        else:
            lines.append(f"{pad}{key}:")
            _emit(val, indent + 1, over, lines)


def render(sections: Mapping[str, Sequence[Param]], values: Mapping[str, Mapping[str, Any]]
           | None = None, header: str = "") -> str:
    """The parameter file text; ``values`` overrides defaults per section."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    for section, specs in sections.items():
        lines.append(f"\"/**/{section}\":" if section != "/**" else "\"/**\":")
        lines.append("  ros__parameters:")
        tree: dict[str, Any] = {}
        for p in specs:
            node = tree
            parts = p.name.split(".")
            for part in parts[:-1]:
                node = node.setdefault(part, {})
            node.setdefault(parts[-1], p)
        _emit(tree, 2, (values or {}).get(section, {}), lines)
        lines.append("")
    return "\n".join(lines)


HEADER = """BSR suite, simulation on one machine: every parameter of every node.
Generated by `python -m bsr_ros.config_gen` from the parameters the nodes declare; edit values
here, and a node refuses to start on a missing, unknown, mistyped or out-of-range value.
Vectors state their order in the comment. Units: m, s, rad, N, N*m unless stated."""


def main(argv: list[str] | None = None) -> int:
    """Print the parameter file."""
    ap = argparse.ArgumentParser(prog="python -m bsr_ros.config_gen")
    ap.add_argument("--serial", action="store_true", help="include the serial backend")
    args = ap.parse_args(argv)
    sys.stdout.write(render(node_specs(serial=args.serial), header=HEADER))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
