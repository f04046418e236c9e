"""The table of scripts/hil_sessions.sh's runs: departures, frames answered, drops, latency."""

import json
import sys
from pathlib import Path

rows = []
for f in sorted(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/hil300").glob("*.json")):
    try:
        s = json.loads(f.read_text())
    except json.JSONDecodeError:
        continue
    t = s.get("twin") or {}
    lat = s.get("latency_ms") or {}
    answered = t.get("commands", 0) / max(t.get("frames", 1), 1)
    rows.append(f"| {f.stem} | {s.get('distance_m', 0):.1f} | {s.get('departures')} ({s.get('departures_at_junctions')}) | "
                f"{100 * answered:.1f} % | {sum((s.get('drops') or {}).values())} | {lat.get('p50', 0):.1f} / "
                f"{lat.get('p99', 0):.1f} | {(s.get('compute_ms') or {}).get('p99', 0):.1f} | {s.get('failsafe_trips')} | "
                f"{t.get('realtime_slips', '-')} | {(s.get('machine') or {}).get('steal_pct', '-')} |")
print("| session | distance (m) | departures (at junctions) | frames answered | drops | latency p50 / p99 (ms) "
      "| car compute p99 (ms) | failsafe trips | clock slips | CPU steal (%) |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
print("\n".join(rows))
