#!/usr/bin/env python3
"""What happened around every late step of a realtime run, from the nodes' event traces.

Run the stack with ``T2S_TRACE_DIR=dir`` in the environment (the simulator and the controller then
write ``dir/<node>-<pid>-<episode>.json``, ``t2s_common.ros.trace``), then::

    python scripts/trace_misses.py dir [--before 25] [--after 4] [--json]

For every ``late`` event of the simulator (a tick whose step had no command yet) it prints the
merged events of both nodes before and after it, with times in ms relative to that tick, and a
verdict: how long the controller had (state published -> tick), how late the tick itself was (its
interval from the previous tick minus the period), and whether the controller had taken the state
by then. Without late steps it says so. ``--json`` ends
with one line: ``{"late": n, "misses": [{"step", "window_ms", "tick_behind_ms", "state_taken",
"answered_after_ms"}, ...]}``.
"""
from __future__ import annotations

import argparse
import bisect
import glob
import json
import os
import sys

PERIOD_NS = 20_000_000


def load(directory: str) -> list[tuple[int, str, str, int]]:
    """All events of the trace files in ``directory``, as (t_ns, node, event, step), time-sorted."""
    events = []
    for path in glob.glob(os.path.join(directory, '*.json')):
        with open(path) as fh:
            trace = json.load(fh)
        events += [(int(t), trace['node'], str(e), int(k)) for t, e, k in trace['events']]
    return sorted(events)


def misses(events: list[tuple[int, str, str, int]]) -> list[dict]:
    """One record per late step: the window the controller had, the tick's own lateness, whether
    the controller had taken the state before the tick, and when its command finally came.
    """
    first: dict[tuple[str, str, int], int] = {}
    for t, node, event, step in events:
        first.setdefault((node, event, step), t)
    ticks = sorted(t for t, node, event, _ in events if node == 'sim' and event == 'tick')
    out = []
    for t, node, event, step in events:
        if node != 'sim' or event != 'late':
            continue
        published = first.get(('sim', 'state_out', step))
        taken = first.get(('controller', 'state_in', step))
        answered = first.get(('controller', 'cmd_out', step))
        n = bisect.bisect_right(ticks, t)            # ticks[n - 1]: this step's tick
        due = ticks[n - 2] + PERIOD_NS if n >= 2 else None
        out.append({
            'step': step,
            'window_ms': None if published is None else round((t - published) * 1e-6, 3),
            'tick_behind_ms': None if due is None else round((t - due) * 1e-6, 3),
            'state_taken': taken is not None and taken < t,
            'answered_after_ms': None if answered is None else round((answered - t) * 1e-6, 3),
        })
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('directory', help='the T2S_TRACE_DIR of the run')
    ap.add_argument('--before', type=int, default=25, help='events shown before each late tick')
    ap.add_argument('--after', type=int, default=4, help='events shown after it')
    ap.add_argument('--json', action='store_true', help='end with the verdicts as one JSON line')
    args = ap.parse_args(argv)
    events = load(args.directory)
    if not events:
        print(f'trace_misses: no trace events in {args.directory}', file=sys.stderr)
        return 1
    verdicts = misses(events)
    print(f'{len(events)} events, {len(verdicts)} late step(s)')
    index = [i for i, e in enumerate(events) if e[1] == 'sim' and e[2] == 'late']
    for i, verdict in zip(index, verdicts):
        t0 = events[i][0]
        print(f"--- late step {verdict['step']}: the controller had {verdict['window_ms']} ms, the "
              f"tick was {verdict['tick_behind_ms']} ms behind its due time, state taken before "
              f"the tick: {verdict['state_taken']}, command published "
              f"{verdict['answered_after_ms']} ms after the tick")
        for t, node, event, step in events[max(0, i - args.before):i + args.after + 1]:
            print(f'{(t - t0) * 1e-6:10.3f} ms  {node:10s} {event:10s} {step}')
    if args.json:
        print(json.dumps({'late': len(verdicts), 'misses': verdicts}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
