"""Fit the thrust-vs-pulse-width tables from bench measurements (``bsr-thruster-calibrate``).

Input: a CSV with a header naming at least the columns ``thruster`` (a name from
``--names`` or a 1-based index), ``pwm_us`` (pulse width [us]) and ``thrust_n`` (measured
thrust [N], positive forward); any other columns are ignored; repeated pulse widths are
averaged. Per thruster the fit

1. averages repeated measurements at one pulse width;
2. makes the curve non-decreasing by weighted isotonic regression (pool-adjacent-violators:
   the closest non-decreasing sequence in the least-squares sense);
3. interpolates it linearly onto the common pulse grid (``--grid``; the bench sweep must
   cover its ends);
4. sets it to zero inside the deadband and forces the sign on either side (a reverse pulse
   never pushes forward);
5. makes it *strictly* monotone beyond the deadband by raising flat steps by ``--min-step``
   N (default 1e-4 N), so that thrust -> pulse has one answer.

Output: a ROS 2 parameter file section (``<node>: ros__parameters: pwm: ...``) on stdout
or in ``--output``, checked by :class:`~bsr_thrusters.pwm.PwmSettings` before it is written.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from bsr_model.config import ConfigError

from .geometry import THRUSTER_PARAMS
from .pwm import N_THRUSTERS, PwmSettings, default_table

__all__ = ["fit_table", "isotonic_increasing", "main", "read_measurements", "to_yaml"]

_DEFAULT_NAMES: tuple[str, ...] = tuple(
    next(p.default for p in THRUSTER_PARAMS if p.name == "thrusters.names"))


def isotonic_increasing(y: Sequence[float], w: Sequence[float] | None = None) -> np.ndarray:
    """Weighted least-squares non-decreasing fit to ``y`` (pool adjacent violators).

    Parameters
    ----------
    y : sequence of float
        Values in the order of their abscissa.
    w : sequence of float, optional
        Positive weights (default 1).

    Returns
    -------
    ndarray
        ``z`` non-decreasing minimising ``sum w (z - y)^2``.
    """
    y = np.asarray(y, float)
    w = np.ones_like(y) if w is None else np.asarray(w, float)
    vals: list[float] = []
    wts: list[float] = []
    sizes: list[int] = []
    for yi, wi in zip(y, w, strict=True):
        vals.append(float(yi))
        wts.append(float(wi))
        sizes.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            wsum = wts[-2] + wts[-1]
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / wsum
            s = sizes[-2] + sizes[-1]
            del vals[-1], wts[-1], sizes[-1]
            vals[-1], wts[-1], sizes[-1] = v, wsum, s
    return np.repeat(vals, sizes)


def read_measurements(path: str | Path, names: Sequence[str]) -> dict[str, list[tuple]]:
    """Read the bench CSV; return ``{name: [(pwm_us, thrust_n), ...]}`` for every name.

    Raises
    ------
    ConfigError
        On a missing file or column, an unknown thruster, a non-numeric value, or a
        thruster without measurements.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"measurement file '{path}' does not exist")
    out: dict[str, list[tuple]] = {n: [] for n in names}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = {"thruster", "pwm_us", "thrust_n"} - set(cols)
        if missing:
            raise ConfigError(f"{path}: missing column(s) {sorted(missing)} (have {cols})")
        for lineno, raw in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
            who = row["thruster"]
            if who not in out:
                if who.isdigit() and 1 <= int(who) <= len(names):
                    who = names[int(who) - 1]
                else:
                    raise ConfigError(f"{path}:{lineno}: unknown thruster {row['thruster']!r} "
                                      f"(expected one of {list(names)} or 1..{len(names)})")
            try:
                p, t = float(row["pwm_us"]), float(row["thrust_n"])
            except ValueError as exc:
                raise ConfigError(f"{path}:{lineno}: pwm_us and thrust_n must be numbers, "
                                  f"got {row['pwm_us']!r}, {row['thrust_n']!r}") from exc
            if not (math.isfinite(p) and math.isfinite(t)):
                raise ConfigError(f"{path}:{lineno}: values must be finite")
            out[who].append((p, t))
    for n, rows in out.items():
        if not rows:
            raise ConfigError(f"{path}: no measurements for thruster '{n}'")
    return out


def fit_table(rows: Sequence[tuple[float, float]], grid: Sequence[float], neutral_us: int,
              deadband_us: int, min_step_n: float = 1e-4, who: str = "") -> list[float]:
    """Fit one thruster's thrust [N] at the ``grid`` pulses [us] (module docstring).

    Raises
    ------
    ConfigError
        If the measurements do not cover the grid's ends.
    """
    data = np.asarray(rows, float)
    pw, inv = np.unique(data[:, 0], return_inverse=True)
    counts = np.bincount(inv).astype(float)
    mean = np.bincount(inv, weights=data[:, 1]) / counts
    mono = isotonic_increasing(mean, counts)
    g = np.asarray(grid, float)
    if pw[0] > g[0] or pw[-1] < g[-1]:
        raise ConfigError(f"thruster '{who}': measurements span [{pw[0]}, {pw[-1]}] us, "
                          f"the grid needs [{g[0]}, {g[-1]}] us")
    t = np.interp(g, pw, mono)
    lo_db, hi_db = neutral_us - deadband_us, neutral_us + deadband_us
    t[(g >= lo_db) & (g <= hi_db)] = 0.0
    fwd = np.flatnonzero(g > hi_db)
    rev = np.flatnonzero(g < lo_db)[::-1]
    prev = 0.0
    for j in fwd:
        t[j] = max(t[j], prev + min_step_n)
        prev = t[j]
    prev = 0.0
    for j in rev:
        t[j] = min(t[j], prev - min_step_n)
        prev = t[j]
    return [round(float(v), 6) + 0.0 for v in t]


def to_yaml(settings: PwmSettings, node: str) -> str:
    """A ROS 2 parameter file section holding the ``pwm`` parameters of ``node``."""
    flat = settings.to_flat()
    pwm = {k.split(".", 1)[1]: v for k, v in flat.items()}
    doc = {node: {"ros__parameters": {"pwm": pwm}}}
    head = ("# Thrust vs pulse-width calibration written by bsr-thruster-calibrate.\n"
            "# pwm.table_us: pulse grid [us]; pwm.thrust_<k>_n: thrust [N] of the k-th\n"
            "# thruster of thrusters.names at each grid pulse.\n")
    return head + yaml.safe_dump(doc, default_flow_style=None, sort_keys=False, width=100)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bsr-thruster-calibrate",
        description="Fit monotone thrust-vs-pulse-width tables from a bench CSV "
                    "(columns thruster,pwm_us,thrust_n) and write the pwm parameter section.")
    ap.add_argument("csv", help="bench measurements (CSV with header)")
    ap.add_argument("-o", "--output", help="write the YAML here instead of stdout")
    ap.add_argument("--node", default="thruster_driver",
                    help="parameter-file section name (default: thruster_driver)")
    ap.add_argument("--names", default=",".join(_DEFAULT_NAMES),
                    help="thruster names in thrusters.names order, comma-separated")
    ap.add_argument("--grid", help="pulse grid [us], comma-separated, strictly increasing "
                                   "(default: 1100-1900 every 50 plus the deadband edges)")
    d = PwmSettings()
    ap.add_argument("--neutral-us", type=int, default=d.neutral_us)
    ap.add_argument("--deadband-us", type=int, default=d.deadband_us)
    ap.add_argument("--min-us", type=int, default=d.min_us)
    ap.add_argument("--max-us", type=int, default=d.max_us)
    ap.add_argument("--zero-thrust-n", type=float, default=d.zero_thrust_n)
    ap.add_argument("--min-step", type=float, default=1e-4,
                    help="smallest thrust step between grid points beyond the deadband [N]")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``bsr-thruster-calibrate``; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        names = [n.strip() for n in args.names.split(",") if n.strip()]
        if len(names) != N_THRUSTERS or len(set(names)) != N_THRUSTERS:
            raise ConfigError(f"--names must give {N_THRUSTERS} distinct names, got {names}")
        if args.grid:
            try:
                grid = [float(v) for v in args.grid.split(",")]
            except ValueError as exc:
                raise ConfigError(f"--grid must be comma-separated numbers: {exc}") from exc
        else:
            grid = list(default_table()[0])
        if not (args.min_step > 0 and math.isfinite(args.min_step)):
            raise ConfigError(f"--min-step must be > 0, got {args.min_step}")
        data = read_measurements(args.csv, names)
        tables = [fit_table(data[n], grid, args.neutral_us, args.deadband_us,
                            args.min_step, who=n) for n in names]
        settings = PwmSettings(neutral_us=args.neutral_us, deadband_us=args.deadband_us,
                               min_us=args.min_us, max_us=args.max_us,
                               zero_thrust_n=args.zero_thrust_n, table_us=tuple(grid),
                               thrust_n=tuple(tuple(t) for t in tables))
        text = to_yaml(settings, args.node)
        if args.output:
            Path(args.output).write_text(text)
        else:
            sys.stdout.write(text)
    except (ConfigError, OSError) as exc:
        print(f"bsr-thruster-calibrate: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
