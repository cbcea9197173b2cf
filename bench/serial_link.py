"""Benchmark: the driver's serial link and the MCU emulator over a pseudo-terminal.

20 Hz command frames for --duration seconds (default 60) from ``SerialLink`` to the firmware
emulator ``McuEmulator``; prints lost / rejected frames, pulse-width mismatches, status echoes,
firmware watchdog trips, ``send()`` cost and send-to-MCU latency.

Usage: python bench/serial_link.py [--duration 60]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from bsr_thrusters.emulator import McuEmulator
from bsr_thrusters.serial_link import LinkState, SerialLink, SerialSettings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    n = int(round(args.duration * 20))
    with tempfile.TemporaryDirectory() as tmp:
        port = Path(tmp) / "ttyBSR"
        emu = McuEmulator(link_path=port)
        emu.start()
        try:
            link = SerialLink(SerialSettings(port=str(port)))
            with link:
                if not link.wait_for_state(LinkState.UP, 5.0):
                    raise SystemExit("bench/serial_link.py: link did not come up")
                sent, send_t, send_dt = [], [], []
                t0 = time.monotonic()
                for k in range(n):
                    delay = t0 + 0.05 * k - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    pulses = (1100 + (13 * k) % 801, 1900 - (7 * k) % 801,
                              1500 + k % 400, 1499 - k % 400)
                    ts = time.monotonic()
                    link.send(pulses, servo_deg=[(k % 90) * 0.5] * 12, armed=True)
                    send_dt.append(time.monotonic() - ts)
                    sent.append(pulses)
                    send_t.append(ts)
                emu.wait_for(lambda e: len(e.accepted) >= n, 3.0)
                time.sleep(0.2)
                got = list(emu.accepted)
                st = link.stats()
        finally:
            emu.stop()
    c = emu.counters
    by_seq = {f.seq: (t, f) for t, f in got}
    mismatch = sum(1 for k in range(n) if k in by_seq and by_seq[k][1].pulses_us != sent[k])
    lat = np.array([by_seq[k][0] - send_t[k] for k in range(n) if k in by_seq]) * 1e3
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {n} frames at 20 Hz ({args.duration:.0f} s) over a pty")
    rows = [
        ("frames sent", st.frames_sent), ("frames accepted by the MCU", c.good),
        ("lost (sequence gaps)", c.lost), ("rejected", c.rejected),
        ("discarded bytes", c.discarded_bytes), ("pulse-width mismatches", mismatch),
        ("superseded before sending", st.superseded), ("status frames received",
                                                      st.status_received),
        ("firmware watchdog trips", emu.watchdog_trips),
        ("send() max [ms]", f"{max(send_dt) * 1e3:.3f}"),
        ("send->MCU latency median [ms]", f"{np.median(lat):.3f}"),
        ("send->MCU latency p99 [ms]", f"{np.percentile(lat, 99):.3f}"),
        ("send->MCU latency max [ms]", f"{lat.max():.3f}"),
    ]
    for name, val in rows:
        print(f"{name:<34}{val:>12}")


if __name__ == "__main__":
    main()
