#!/usr/bin/env python3
"""Recover the complete chunks of a truncated MCAP recording into a clean file.

    mcap_recover.py BROKEN.mcap OUT.mcap [--json]

Reads BROKEN front to back (no summary needed), keeps every complete chunk and message, and writes
OUT with a fresh rosbag2 metadata record and summary. Prints what was recovered.
"""
import argparse
import json
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.bag.writer import recover  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('broken', help='truncated .mcap (e.g. from a killed recorder)')
    parser.add_argument('out', help='clean .mcap to write')
    parser.add_argument('--json', action='store_true', help='print the result as one JSON line')
    args = parser.parse_args(argv)
    if args.broken == args.out:
        parser.error('OUT must differ from BROKEN')
    result = recover(args.broken, args.out)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        state = 'complete file' if result['complete'] else 'truncated file'
        print(f'{state}: recovered {result["messages"]} messages in {result["chunks"]} chunks '
              f'({result["bytes_read"]}/{result["bytes_total"]} bytes read) -> {args.out}')
        for topic, n in sorted(result['topics'].items()):
            print(f'  {topic}  {n}')
        if result['error']:
            print(f'  stopped at: {result["error"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
