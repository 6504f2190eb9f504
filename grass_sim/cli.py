"""`grass-sim`: the command-line tool (bench, drive, demo, replay, play).

Heavy modules are imported inside the command that needs them, so `--help` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from grass_sim.errors import GrassSimError


def _device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument('--device', default='cpu', choices=('auto', 'cpu', 'cuda'),
                   help='Warp device')


def cmd_bench(args: argparse.Namespace) -> int:
    """Time the benchmark scenarios."""
    from grass_sim import bench

    result = bench.run(args.scenario or None, args.device, quick=args.quick)
    print(bench.dumps(result) if args.json else bench.format_table(result))
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    """Headless scenario: the built-in tank drives straight across the default field."""
    from grass_sim.scenarios import drive_across

    summary = drive_across(out_dir=Path(args.out), device=args.device, speed=args.speed,
                           precision=args.precision, progress_bar=not args.json)
    print(json.dumps(summary) if args.json else _format_summary(summary))
    return 0


def _format_summary(summary: dict) -> str:
    keys = [('blades', 'blades'), ('steps', 'steps'), ('ms_per_step_median', 'ms/step (median)'),
            ('trampled_area_m2', 'area trampled [m^2]'), ('png', 'map picture'),
            ('mcap', 'session MCAP')]
    return '\n'.join(f'{label:<22} {summary[k]}' for k, label in keys if k in summary)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `grass-sim`."""
    parser = argparse.ArgumentParser(
        prog='grass-sim', formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description='Grass trampled by vehicles, simulated with Warp.')
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('bench', help='time the benchmark scenarios',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _device_arg(p)
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--scenario', action='append', help='run only this scenario (repeatable)')
    p.add_argument('--quick', action='store_true', help='small sizes (a smoke test)')
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser('drive', help='headless: the tank drives across the default field',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _device_arg(p)
    p.add_argument('--out', default='out', help='output folder for the PNG')
    p.add_argument('--speed', type=float, default=5.0, help='tank speed [m/s]')
    p.add_argument('--precision', default='3', help='collision precision: 0..8 or exact')
    p.add_argument('--json', action='store_true', help='print the summary as JSON')
    p.set_defaults(func=cmd_drive)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `grass-sim` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except GrassSimError as exc:
        print(f'grass-sim: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('grass-sim: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
