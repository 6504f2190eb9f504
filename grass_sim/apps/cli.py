"""`grass-sim`: the command-line tool (bench, drive, demo, replay, play, recover, example).

Heavy modules are imported inside the command that needs them, so `--help` is instant.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
import sys

from grass_sim.errors import DEBUG_ENV, debug_wanted, error_line, GrassSimError


def _out(args: argparse.Namespace):
    """Where a command's result goes: the real stdout, even while `--json` redirects it."""
    return getattr(args, 'stdout', None) or sys.stdout


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except None and False (options whose help says what happens)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False):
            return action.help or ''
        return super()._get_help_string(action)


def _device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument('--device', default='cpu', choices=('auto', 'cpu', 'cuda'),
                   help='Warp device')


def cmd_bench(args: argparse.Namespace) -> int:
    """Time the benchmark scenarios."""
    from grass_sim.bench import registry as bench

    result = bench.run(args.scenario or None, args.device, quick=args.quick,
                       progress=lambda line: print(line, file=sys.stderr, flush=True))
    print(bench.dumps(result) if args.json else bench.format_table(result), file=_out(args))
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    """Headless scenario: the built-in tank drives straight across the default field."""
    from grass_sim.apps.scenarios import drive_across

    summary = drive_across(out_dir=Path(args.out), device=args.device, speed=args.speed,
                           precision=args.precision, progress_bar=not args.json,
                           **({} if args.precision_size is None
                              else {'precision_size': args.precision_size}))
    print(json.dumps(summary) if args.json else _format_summary(summary), file=_out(args))
    return 0


def _format_summary(summary: dict) -> str:
    keys = [('bag', 'bag'), ('vehicles', 'vehicles'), ('device', 'device'),
            ('blades', 'blades'), ('steps', 'steps'), ('bag_duration_s', 'bag duration [s]'),
            ('wall_time_s', 'wall time [s]'), ('ms_per_step_median', 'ms/step (median)'),
            ('realtime_factor', 'real-time factor'), ('trampled_area_m2', 'area trampled [m^2]'),
            ('png', 'map picture'), ('panels_png', 'map panels'), ('mcap', 'session MCAP')]
    lines = [f'{label:<22} {_text(summary[k])}' for k, label in keys
             if summary.get(k) is not None]
    for snap in summary.get('snapshots') or []:
        lines.append(f'{"after " + snap["label"]:<22} trampled {snap["trampled_area_m2"]} m^2, '
                     f'damaged {snap["damaged_area_m2"]} m^2'
                     + (f', {snap["png"]}' if snap.get('png') else ''))
    return '\n'.join(lines)


def _text(value: object) -> str:
    return ', '.join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


MAX_WARNINGS = 20
"""Most warning lines printed; the rest are counted."""


def _print_warnings(warnings: list[str]) -> None:
    for line in warnings[:MAX_WARNINGS]:
        print(f'grass-sim: warning: {line}', file=sys.stderr)
    if len(warnings) > MAX_WARNINGS:
        print(f'grass-sim: warning: ... and {len(warnings) - MAX_WARNINGS} more',
              file=sys.stderr)


def _mesh_args(items: list[str] | None) -> dict[str, str]:
    """{topic: mesh} from `--mesh TOPIC=PATH` arguments."""
    from grass_sim.errors import ParameterError

    meshes = {}
    for item in items or []:
        topic, sep, path = item.partition('=')
        if not sep or not topic.strip() or not path.strip():
            raise ParameterError(f'--mesh needs TOPIC=PATH, got {item!r}')
        meshes[topic.strip()] = path.strip()
    return meshes


def _replay_outputs(bag: Path, out: str | None, png: str | None) -> tuple[Path, Path]:
    stem = bag.stem if bag.suffix == '.mcap' else bag.name
    return (Path(out) if out else Path('out') / f'{stem}_replay.mcap',
            Path(png) if png else Path('out') / f'{stem}_map.png')


def cmd_replay(args: argparse.Namespace) -> int:
    """Replay a bag's vehicle poses offline; write the session MCAP and the map PNG."""
    from grass_sim.apps.replay import replay_bag

    bag = Path(args.bag)
    out, png = _replay_outputs(bag, args.out, args.png)
    summary = replay_bag(bag, out=out, png=png, params=args.params,
                         meshes=_mesh_args(args.mesh), device=args.device,
                         progress=not args.json, markers=args.markers,
                         recover_for=args.recover_for, snapshots=args.snapshots)
    _print_warnings(summary.warnings)
    result = summary.to_dict()
    print(json.dumps(result) if args.json else _format_summary(result), file=_out(args))
    return 0


def find_demo_bag() -> Path:
    """`bags/demo.mcap` of the source checkout, else the installed `share/grass_sim/bags/`."""
    from grass_sim.errors import BagError

    candidates = [Path(__file__).resolve().parents[2] / 'bags' / 'demo.mcap']
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in prefixes + [sys.prefix]:
        candidates.append(Path(prefix) / 'share' / 'grass_sim' / 'bags' / 'demo.mcap')
    for path in candidates:
        if path.is_file():
            return path
    raise BagError('demo bag not found; looked for ' + ', '.join(map(str, candidates)))


def cmd_demo(args: argparse.Namespace) -> int:
    """Replay the demo bag on the default field; write out/demo_session.mcap and the PNG."""
    from grass_sim.apps.replay import replay_bag

    bag = find_demo_bag()
    out_dir = Path(args.out_dir)
    print(f'grass-sim demo: replaying {bag} (60 s: a tank drives a figure-eight, then a rover '
          'crosses) on the default field, centred on the path ...', flush=True)
    summary = replay_bag(bag, out=out_dir / 'demo_session.mcap',
                         png=out_dir / 'demo_map.png', device=args.device,
                         progress=not args.json)
    _print_warnings(summary.warnings)
    result = summary.to_dict()
    if args.json:
        print(json.dumps(result), file=_out(args))
        return 0
    print(_format_summary({k: v for k, v in result.items() if k not in ('png', 'mcap')}))
    print(f'\nmap picture:  {Path(summary.png).resolve()}\n'
          f'session MCAP: {Path(summary.mcap).resolve()} (open it in Foxglove, or '
          '`ros2 bag play` it)')
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    """Publish a bag on live ROS topics with /clock (rclpy)."""
    from grass_sim.ros.play import run_play

    return run_play(args.bag, rate=args.rate, loop=args.loop, topics=args.topics,
                    clock_hz=args.clock_hz, delay_s=args.delay)


def cmd_recover(args: argparse.Namespace) -> int:
    """Turn a cut or damaged recording into a complete MCAP file."""
    import dataclasses

    from grass_sim.io.recover import recover_bag
    from grass_sim.paths import check_writable

    src = Path(args.bag)
    out = Path(args.out) if args.out else src.with_name(src.stem + '_recovered.mcap')
    if src.resolve() != out.resolve():       # recover_bag refuses that case itself
        check_writable(out, '--out')         # before reading the whole recording
    report = recover_bag(src, out)
    _print_warnings(report.warnings)
    if args.json:
        result = {k: (str(v) if isinstance(v, Path) else v)
                  for k, v in dataclasses.asdict(report).items()}
        print(json.dumps(result), file=_out(args))
    else:
        print(report.summary_line(), file=_out(args))
    return 0


def cmd_example(args: argparse.Namespace) -> int:
    """Run an example beside another program (`mujoco-rover`: a MuJoCo rover, grass_node)."""
    from grass_sim.apps.examples.mujoco_rover import format_summary, run_rover

    run = run_rover(duration_s=args.duration, record=args.record, device=args.device,
                    png=args.png, log=lambda line: print(f'grass-sim example: {line}',
                                                         file=sys.stderr, flush=True))
    out = json.dumps(run.summary) if args.json else format_summary(run.summary)
    print(out, file=_out(args))
    return 0


def _add_example(sub) -> None:
    p = sub.add_parser(
        'example', help='grass_node beside a vehicle simulator (mujoco-rover)',
        description="mujoco-rover: a 50 kg skid-steer rover drives a scripted course in MuJoCo "
        "(500 Hz), publishing /clock, /rover/odom and /rover/wheel_contacts; grass_node runs "
        "as its own process on sim time and tramples where the rover goes. Needs the extra: "
        "pip install 'grass_sim[mujoco]'.", formatter_class=_Help)
    p.add_argument('name', choices=('mujoco-rover',), help='the example')
    p.add_argument('--duration', type=float, metavar='S',
                   help='simulated time [s] (default: the whole course, about 22 s)')
    p.add_argument('--record', metavar='OUT.mcap', help="record the session with grass_node's "
                   'recorder (record.path)')
    p.add_argument('--device', default='cpu', choices=('cpu', 'cuda'),
                   help="grass_node's Warp device")
    p.add_argument('--png', metavar='MAP.png',
                   help="write grass_node's map with MuJoCo's wheel contacts on top")
    p.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    p.set_defaults(func=cmd_example)


def _add_recover(sub) -> None:
    p = sub.add_parser(
        'recover', help='make a cut or damaged MCAP recording complete again',
        description='Reads every message that can still be read from a recording cut by a '
        'crash, a kill or a full disk (or damaged on disk) and writes them into a complete '
        'MCAP file (summary, footer, indexes, schemas, QoS metadata) that rosbags, '
        '`ros2 bag play` and Foxglove open.', formatter_class=_Help)
    p.add_argument('bag', help='the damaged .mcap file')
    p.add_argument('--out', metavar='OUT.mcap',
                   help='the complete file to write (default: <bag>_recovered.mcap)')
    p.add_argument('--json', action='store_true', help='print the report as one JSON object')
    p.set_defaults(func=cmd_recover)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `grass-sim`."""
    parser = argparse.ArgumentParser(
        prog='grass-sim', formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description='Grass trampled by vehicles, simulated with Warp.')
    parser.add_argument('--debug', action='store_true',
                        help=f'show full tracebacks (also {DEBUG_ENV}=1)')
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
    p.add_argument('--precision', default='auto',
                   help='collision precision: auto (boxes down to precision_size), 0..8 or exact')
    p.add_argument('--precision-size', type=float, default=None,
                   help='largest edge of a box where the descent stops at auto [m] '
                   '(default: SolverConfig.precision_size, 0.3)')
    p.add_argument('--json', action='store_true', help='print the summary as JSON')
    p.set_defaults(func=cmd_drive)
    _add_replay(sub)
    _add_demo(sub)
    _add_play(sub)
    _add_recover(sub)
    _add_example(sub)
    return parser


def _add_replay(sub) -> None:
    p = sub.add_parser(
        'replay', help='replay a rosbag2 MCAP offline: session MCAP + trampling map PNG',
        description='Steps the simulator in bag time at a fixed dt with the vehicle poses of '
        'every PoseStamped/Odometry topic (or the vehicles of --params), faster than real '
        'time, and writes the session MCAP and a PNG of the final trampling map.',
        formatter_class=_Help)
    p.add_argument('bag', help='rosbag2 MCAP file or bag directory')
    p.add_argument('--out', metavar='OUT.mcap',
                   help='session MCAP to write (default: out/<bag>_replay.mcap)')
    p.add_argument('--png', metavar='MAP.png',
                   help='PNG of the final map (default: out/<bag>_map.png)')
    p.add_argument('--params', metavar='FILE.yaml', help='node parameter file')
    p.add_argument('--mesh', action='append', metavar='TOPIC=PATH',
                   help='mesh of the vehicle on TOPIC (repeatable; default builtin:tank)')
    _device_arg(p)
    p.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    p.add_argument('--markers', action='store_true',
                   help='also write /grass_sim/markers (marker_rate_hz, default 1 Hz)')
    p.add_argument('--recover-for', metavar='DURATION',
                   help='after the bag, let the grass recover this long (30min, 1h, 48h, 2d '
                   'or seconds) and write every map at its end (and at --snapshots)')
    p.add_argument('--snapshots', metavar='T1,T2,...',
                   help='times after the end of the bag (e.g. 1h,12h,48h, none beyond '
                   '--recover-for, which defaults to the last) at which every map goes to the '
                   'MCAP and the panels trampling | damage | track age to <png stem>_<T>.png')
    p.set_defaults(func=cmd_replay)


def _add_demo(sub) -> None:
    p = sub.add_parser('demo', help='replay the 60 s demo bag on the default field',
                       formatter_class=_Help)
    p.add_argument('--out-dir', default='out',
                   help='where demo_session.mcap and demo_map.png are written')
    _device_arg(p)
    p.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    p.set_defaults(func=cmd_demo)


def _add_play(sub) -> None:
    p = sub.add_parser(
        'play', help='publish a bag on live topics with /clock (like ros2 bag play --clock)',
        formatter_class=_Help)
    p.add_argument('bag', help='rosbag2 MCAP file or bag directory')
    p.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    p.add_argument('--loop', action='store_true', help='start again at the end (the clock '
                   'jumps back)')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('--clock-hz', type=float, default=40.0,
                   help='/clock publish rate in wall time [Hz]; 0 = no /clock')
    p.add_argument('--delay', type=float, default=0.5,
                   help='wait this long after creating the publishers, for discovery [s]')
    p.set_defaults(func=cmd_play)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `grass-sim` console script.

    Returns:
        0 on success, 2 for bad input (arguments, files, parameters; one line on stderr),
        1 for an unexpected failure (one line, the traceback with `--debug`), 130 on Ctrl-C.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_wanted(argv)                 # `--debug` anywhere on the line
    args = build_parser().parse_args([a for a in argv if a != '--debug'])
    try:
        args.stdout = sys.stdout
        if getattr(args, 'json', False):  # stdout holds only the JSON (Warp prints a banner)
            with contextlib.redirect_stdout(sys.stderr):
                return int(args.func(args) or 0)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print('grass-sim: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every failure ends in one line, see error_line
        if debug:
            raise
        print(error_line('grass-sim', exc), file=sys.stderr)
        return 2 if isinstance(exc, (GrassSimError, OSError)) else 1


if __name__ == '__main__':
    sys.exit(main())
