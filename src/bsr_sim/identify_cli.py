"""``bsr-identify``: re-identify the surge and yaw models (Eq. 10-11) from a logged run.

Usage::

    bsr-identify SOURCE [--out model.yaml] [--json] [--skip-poorly-determined]
                 [--drag literal|fossen] [--config FILE] [--window S]

``SOURCE`` is a CSV time series as ``bsr-simulate --out`` and ``bsr-launch sim --out`` write
it (header ``t,x,y,theta,u,r,...,Fu,Fr,...``; row ``k`` holds the measured pose at ``t[k]`` and
the thrust command ``[Fu, Fr]`` held from ``t[k]`` to ``t[k+1]``), or an MCAP recording of
:mod:`bsr_ros.recorder` (the ``.mcap`` file or its directory; positions from
``localization/camera_fix``, headings from ``imu/data``, thrust from
``thrusters/wrench_applied`` or ``cmd/wrench``, see :func:`load_mcap`). From a CSV only ``t``,
``x``, ``y``, ``theta``, ``Fu`` and ``Fr`` are used: as in the paper the speeds come from
differencing the positions and headings (:func:`bsr_model.identification.identify`), the
logged ``u`` and ``r`` columns are ignored.

The estimates are printed with their covariance-based standard uncertainty, the fit quality of
each equation (R^2, normalised RMS residual, condition number of the scaled information
matrix, estimated measurement noise) and the identification's warnings (missing excitation,
poorly determined parameters). ``--out`` writes a ROS 2 parameter file::

    /**:
      ros__parameters:
        model: {drag: ..., a1: ..., a2: ..., a3: ..., b1: ..., b2: ..., b3: ...}

that :meth:`bsr_model.params.ModelParams.from_yaml` loads; each value carries its
uncertainty as a comment. With ``--skip-poorly-determined`` the flagged parameters keep their
base value (the paper's, or the model of ``--config``).

Exit status: 0 when the identification ran (warnings included), 1 when the estimates cannot
be written as a valid model (e.g. a negative inertia; try ``--skip-poorly-determined``),
2 on bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsr_model.config import ConfigError, load_ros_params
from bsr_model.identification import (
    IdentificationError,
    IdentificationResult,
    IdentificationSettings,
    identify,
)
from bsr_model.params import ModelParams

__all__ = ["Record", "SourceError", "load_csv", "load_mcap", "load_record", "main",
           "model_yaml"]

#: Columns of the CSV time series the identification needs.
REQUIRED_COLUMNS = ("t", "x", "y", "theta", "Fu", "Fr")
NAMES = ("a1", "a2", "a3", "b1", "b2", "b3")
_UNITS = {"a1": "N*m*s^2/rad", "a2": "N*m*s/rad", "a3": "N*m*s^2/rad^2",
          "b1": "kg", "b2": "N*s/m", "b3": "N*s^2/m^2"}


class SourceError(ValueError):
    """The SOURCE file is missing, of an unknown kind or malformed; the message says where."""


@dataclass(frozen=True)
class Record:
    """A logged run reduced to what the identification needs.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times [s].
    x, y : ndarray, shape (N,)
        Measured position in ``pool`` [m].
    theta : ndarray, shape (N,)
        Measured heading [rad] (wrapped or continuous).
    tau : ndarray, shape (N, 2)
        Thrust command ``[Fu N, Fr N*m]`` held from ``t[k]`` to ``t[k+1]``.
    source : str
        Where it came from.
    """

    t: NDArray
    x: NDArray
    y: NDArray
    theta: NDArray
    tau: NDArray
    source: str


def load_csv(path: str | Path) -> Record:
    """Read a ``bsr-simulate --out`` / ``bsr-launch sim --out`` CSV time series.

    Raises
    ------
    SourceError
        Missing file or columns, a non-numeric or non-finite value (naming line and column),
        or fewer than 3 rows.
    """
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"'{path}' does not exist")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [c.strip() for c in next(reader)]
        except StopIteration:
            raise SourceError(f"'{path}' is empty") from None
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise SourceError(f"'{path}' lacks the column(s) {', '.join(missing)} (needs "
                              f"{', '.join(REQUIRED_COLUMNS)})")
        idx = [header.index(c) for c in REQUIRED_COLUMNS]
        rows = []
        for line, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < len(header):
                raise SourceError(f"'{path}' line {line}: {len(row)} fields, the header has "
                                  f"{len(header)}")
            vals = []
            for i, name in zip(idx, REQUIRED_COLUMNS, strict=True):
                try:
                    v = float(row[i])
                except ValueError:
                    raise SourceError(f"'{path}' line {line}: column {name} is not a number "
                                      f"({row[i]!r})") from None
                if not math.isfinite(v):
                    raise SourceError(f"'{path}' line {line}: column {name} is not finite")
                vals.append(v)
            rows.append(vals)
    if len(rows) < 3:
        raise SourceError(f"'{path}' has {len(rows)} data rows; need at least 3")
    a = np.array(rows)
    return Record(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:6], str(path))


#: Topics read from an MCAP recording, in order of preference (relative to the namespace).
POSITION_TOPICS = ("localization/camera_fix", "odom")
HEADING_TOPICS = ("imu/data",)
WRENCH_TOPICS = ("thrusters/wrench_applied", "cmd/wrench")


def _find_topic(topics: Any, names: tuple[str, ...], where: str) -> str | None:
    """The recorded topic (fully qualified) for the first of ``names`` present."""
    for name in names:
        hits = sorted(t for t in topics if t == "/" + name or t.endswith("/" + name))
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise SourceError(f"'{where}': several namespaces record {name} "
                              f"({', '.join(hits)}); identification needs one robot")
    return None


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _yaw(q: Any) -> float:
    """Yaw [rad] of a quaternion (rotation about z first, REP-103)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _held_mean(switch_t: NDArray, values: NDArray, grid: NDArray) -> NDArray:
    """Time mean over each ``[grid[k], grid[k+1])`` of a signal that takes ``values[j]`` from
    ``switch_t[j]`` on (zero before the first switch); shape (len(grid) - 1, m)."""
    seg = np.diff(switch_t)
    cum = np.vstack([np.zeros((1, values.shape[1])),
                     np.cumsum(values[:-1] * seg[:, None], axis=0)])

    def integral(t: NDArray) -> NDArray:
        j = np.searchsorted(switch_t, t, side="right") - 1
        out = np.zeros((t.size, values.shape[1]))
        ok = j >= 0
        jj = j[ok]
        out[ok] = cum[jj] + values[jj] * (t[ok] - switch_t[jj])[:, None]
        return out

    F = integral(grid)
    return np.diff(F, axis=0) / np.diff(grid)[:, None]


def load_mcap(path: str | Path) -> Record:
    """Read a recording of :mod:`bsr_ros.recorder` (an ``.mcap`` file or its directory).

    Positions come from ``localization/camera_fix`` (the raw camera fixes; ``odom`` if no fix
    was recorded), headings from ``imu/data`` at the same stamps (the fix's own orientation
    without an IMU), and the thrust from ``thrusters/wrench_applied`` (the wrench the
    allocated thrusts give; ``cmd/wrench`` if absent). Repeated stamps (the lockstep start
    republishes ``t_0``) keep their first message. The wrench stamped ``t_k`` (it answers the
    measurements of ``t_k``) is held until the next wrench stamp; over each interval between
    two fixes the time mean of that held wrench is the interval's input (the exact one when
    no fix is missing).

    Raises
    ------
    SourceError
        Unreadable recording, or missing position or wrench topics.
    """
    where = str(path)
    try:
        from bsr_ros.recorder import RecordingError, read_recording
    except ImportError as exc:  # the mcap readers are optional dependencies
        raise SourceError(f"'{where}': reading MCAP needs the 'mcap' and 'mcap_ros2' "
                          f"packages ({exc})") from None
    try:
        probe = read_recording(path, decode=[])
        pos_topic = _find_topic(probe.topics, POSITION_TOPICS, where)
        head_topic = _find_topic(probe.topics, HEADING_TOPICS, where)
        wr_topic = None
        counts = probe.counts()
        for name in WRENCH_TOPICS:   # the first wrench topic that has messages
            cand = _find_topic(probe.topics, (name,), where)
            if cand is not None and counts.get(cand, 0):
                wr_topic = cand
                break
        if pos_topic is None or not counts.get(pos_topic, 0):
            raise SourceError(f"'{where}': no {' or '.join(POSITION_TOPICS)} messages")
        if wr_topic is None:
            raise SourceError(f"'{where}': no {' or '.join(WRENCH_TOPICS)} messages")
        topics = [t for t in (pos_topic, head_topic, wr_topic) if t]
        rec = read_recording(path, decode=topics)
    except RecordingError as exc:
        raise SourceError(str(exc)) from None
    fixes: dict[int, tuple[float, float, float]] = {}
    for m in rec.on(pos_topic):
        pose = m.message.pose.pose
        fixes.setdefault(_stamp_ns(m.message),
                         (pose.position.x, pose.position.y, _yaw(pose.orientation)))
    imu: dict[int, float] = {}
    if head_topic:
        for m in rec.on(head_topic):
            imu.setdefault(_stamp_ns(m.message), _yaw(m.message.orientation))
    wrench: dict[int, tuple[float, float]] = {}
    for m in rec.on(wr_topic):
        w = m.message.wrench
        wrench.setdefault(_stamp_ns(m.message), (w.force.x, w.torque.z))
    ks = np.array(sorted(fixes), dtype=np.int64)
    if imu:
        # the IMU sample of each fix's stamp (nearest within half a sample interval)
        ik = np.array(sorted(imu), dtype=np.int64)
        half = 0.5 * float(np.median(np.diff(ks))) if ks.size > 1 else 0.0
        j = np.searchsorted(ik, ks)
        lo, hi = np.clip(j - 1, 0, ik.size - 1), np.clip(j, 0, ik.size - 1)
        near = np.where(np.abs(ik[hi] - ks) < np.abs(ik[lo] - ks), hi, lo)
        ok = np.abs(ik[near] - ks) <= half
        ks, near = ks[ok], near[ok]
        heading = np.array([imu[int(ik[i])] for i in near])
    else:
        heading = np.array([fixes[int(k)][2] for k in ks])
    if ks.size < 3:
        raise SourceError(f"'{where}': {ks.size} usable position samples; need at least 3")
    xy = np.array([fixes[int(k)][:2] for k in ks])
    wk = np.array(sorted(wrench), dtype=np.int64)
    wv = np.array([wrench[int(k)] for k in wk])
    t0 = int(ks[0])
    t = (ks - t0) * 1e-9
    tau = _held_mean((wk - t0) * 1e-9, wv, t)
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(heading))
            and np.all(np.isfinite(tau))):
        raise SourceError(f"'{where}': non-finite poses or wrenches")
    return Record(t, xy[:, 0], xy[:, 1], heading, tau,
                  f"{where} ({pos_topic}, {head_topic or pos_topic} heading, {wr_topic})")


def load_record(path: str | Path) -> Record:
    """Load SOURCE: a ``.csv`` time series, or an MCAP recording (``.mcap`` file or a
    recording directory holding one)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return load_csv(p)
    if suffix == ".mcap" or (p.is_dir() and any(p.glob("*.mcap"))):
        return load_mcap(p)
    if not p.exists():
        raise SourceError(f"'{p}' does not exist")
    raise SourceError(f"'{p}': unknown source kind '{suffix or '(none)'}'; expected a .csv "
                      "time series or an MCAP recording")


# --------------------------------------------------------------------------- output
def _yaml_float(v: float) -> str:
    """A float PyYAML and the ROS 2 parser both read as a float (never as a string)."""
    s = repr(float(f"{v:.7g}"))
    mant, _, exp = s.partition("e")
    if exp and "." not in mant:
        s = f"{mant}.0e{exp}"
    return s


def _chosen(res: IdentificationResult, base: ModelParams, drag: str,
            skip: bool) -> tuple[ModelParams, set[str]]:
    """The model to write (validated) and the names kept from ``base``."""
    model = res.to_model_params(base.replace(drag=drag), skip_poorly_determined=skip)
    return model, set(res.poorly_determined) if skip else set()


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def model_yaml(res: IdentificationResult, base: ModelParams, drag: str = "literal",
               skip_poorly_determined: bool = False, source: str = "") -> str:
    """The identified model as a ROS 2 parameter file (``/**: ros__parameters: model:``).

    Parameters
    ----------
    res : IdentificationResult
        The identification.
    base : ModelParams
        Values for parameters kept from the base model (``skip_poorly_determined``).
    drag : {"literal", "fossen"}
        Drag reading the quadratic coefficients are written for (``model.drag``).
    skip_poorly_determined : bool
        Keep ``base``'s value for the estimates flagged as poorly determined.
    source : str
        Named in the header comment.

    Raises
    ------
    bsr_model.identification.IdentificationError
        A quadratic coefficient the ``fossen`` reading cannot represent.
    bsr_model.config.ConfigError
        A value outside the model parameter's declared range (e.g. a1 <= 0).
    """
    model, kept = _chosen(res, base, drag, skip_poorly_determined)
    std, vals = res.std, res.values
    lines = [f"# Model identified by bsr-identify{' from ' + source if source else ''}",
             "# (RLS on Eq. 10-11, speeds by differencing positions and headings).",
             "# Comment per value: estimate +- standard uncertainty (covariance based).",
             f"# Fit: yaw R^2 {res.yaw.r2:.6f}, surge R^2 {res.surge.r2:.6f}; excitation "
             f"{'ok' if res.excitation_ok else 'INSUFFICIENT'}.",
             "/**:", "  ros__parameters:", "    model:", f"      drag: {drag}"]
    for name in NAMES:
        v = getattr(model, name)
        rel = std[name] / abs(vals[name]) if vals[name] != 0.0 else math.inf
        note = f"{vals[name]:.5g} +- {std[name]:.2g} ({100.0 * rel:.1f} %) [{_UNITS[name]}]"
        if name in kept:
            note = f"base value kept; estimate {note} is poorly determined"
        elif name in res.poorly_determined:
            note += " POORLY DETERMINED"
        lines.append(f"      {name}: {_yaml_float(v)}  # {note}")
    return "\n".join(lines) + "\n"


def _summary(rec: Record, res: IdentificationResult, base: ModelParams) -> dict[str, Any]:
    dt = np.diff(rec.t)
    est = {}
    for name in NAMES:
        v, s = res.values[name], res.std[name]
        est[name] = {"value": _num(v), "std": _num(s),
                     "rel_std": _num(s / abs(v)) if v != 0.0 else None,
                     "base": float(getattr(base, name)),
                     "poorly_determined": name in res.poorly_determined}
    eqs = {}
    for tag, fit in (("yaw", res.yaw), ("surge", res.surge)):
        eqs[tag] = {"parameters": list(fit.names), "r2": _num(fit.r2),
                    "nrmse": _num(fit.nrmse), "condition": _num(fit.condition),
                    "excitation_ok": fit.excitation_ok,
                    "noise_std": fit.noise_std, "noise_ratio": fit.noise_ratio,
                    "rows": fit.n_rows}
    return {"source": rec.source, "samples": int(rec.t.size),
            "duration_s": float(rec.t[-1] - rec.t[0]), "sample_time_s": float(np.median(dt)),
            "estimates": est, "equations": eqs, "excitation_ok": res.excitation_ok,
            "poorly_determined": list(res.poorly_determined), "warnings": list(res.warnings)}


def _f(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _format(summary: dict[str, Any]) -> str:
    s = summary
    T = s["sample_time_s"]
    out = [f"{s['source']}: {s['samples']} samples, {s['duration_s']:.1f} s, "
           f"T = {T:.3f} s ({1.0 / T:.1f} Hz)", "",
           f"{'param':<6}{'estimate':>13}{'std':>11}{'rel std':>10}{'base':>13}  unit"]
    for name in NAMES:
        e = s["estimates"][name]
        flag = "  POORLY DETERMINED" if e["poorly_determined"] else ""
        rel = None if e["rel_std"] is None else 100.0 * e["rel_std"]
        out.append(f"{name:<6}{_f(e['value'], '.5g'):>13}{_f(e['std'], '.2g'):>11}"
                   f"{_f(rel, '.1f'):>9}%{e['base']:>13.5g}  {_UNITS[name]}{flag}")
    out.append("")
    for tag, unit in (("yaw", "rad"), ("surge", "m")):
        q = s["equations"][tag]
        out.append(f"{tag:<6}({', '.join(q['parameters'])}): R^2 {_f(q['r2'], '.6f')}, NRMSE "
                   f"{_f(q['nrmse'], '.4f')}, condition {_f(q['condition'], '.3g')}"
                   f"{'' if q['excitation_ok'] else ' (LACKS EXCITATION)'}, noise "
                   f"{q['noise_std']:.3g} {unit}, {q['rows']} rows")
    return "\n".join(out)


# ----------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bsr-identify", description=__doc__.splitlines()[0])
    ap.add_argument("source", metavar="SOURCE", help="CSV time series (t,x,y,theta,...,Fu,Fr) "
                    "or MCAP recording (.mcap file or recording directory)")
    ap.add_argument("--out", default=None, help="write the identified model as a ROS 2 "
                    "parameter file (YAML)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--skip-poorly-determined", action="store_true",
                    help="write the base value for parameters flagged as poorly determined")
    ap.add_argument("--drag", choices=("literal", "fossen"), default=None,
                    help="drag reading to write the model for (default: the base model's)")
    ap.add_argument("--config", default=None, help="ROS parameter file: base model from /**, "
                    "identification.* from /** or the 'identify' section")
    ap.add_argument("--window", type=float, default=None,
                    help="averaging window of one regression row [s] (default 2)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        flat = load_ros_params(args.config, "identify") if args.config else {}
        base = ModelParams.from_flat(flat, where=args.config or "")
        settings = IdentificationSettings.from_flat(flat, where=args.config or "")
        if args.window is not None:
            settings = settings.replace(window_s=args.window)
        rec = load_record(args.source)
        res = identify(rec.t, rec.x, rec.y, rec.theta, rec.tau, settings)
    except (ConfigError, SourceError, IdentificationError) as exc:
        print(f"bsr-identify: {exc}", file=sys.stderr)
        return 2
    drag = args.drag or base.drag
    summary = _summary(rec, res, base)
    status = 0
    if args.out:
        try:
            text = model_yaml(res, base, drag, args.skip_poorly_determined,
                              source=Path(rec.source).name)
            Path(args.out).write_text(text)
            summary["out"] = str(args.out)
            summary["kept_base"] = sorted(set(res.poorly_determined)
                                          if args.skip_poorly_determined else set())
        except (ConfigError, IdentificationError) as exc:
            print(f"bsr-identify: cannot write the model: {exc}", file=sys.stderr)
            status = 1
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(_format(summary))
        if "out" in summary:
            print(f"\nwrote {summary['out']}")
    for w in res.warnings:
        print(f"bsr-identify: warning: {w}", file=sys.stderr)
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
