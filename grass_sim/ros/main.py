# SPDX-License-Identifier: Apache-2.0
"""The `grass_node` entry point: command line, parameter files, signals, spin, shutdown.

`main` is also importable as `grass_sim.ros.node.main` (the console script's path).
"""

from __future__ import annotations

import os
import re
import signal
import sys
from typing import Any, Sequence

import rclpy
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from grass_sim.errors import debug_wanted, error_line, GrassSimError
from grass_sim.io.params_file import load_param_yaml
from grass_sim.ros import params

SWITCH_INTERVAL_S = 0.001
"""Python thread switch interval `grass_node` runs with [s] (default 0.005): a step's kernel
launches get the GIL back sooner while the output worker builds markers."""

PUBLICATION_MODE_ENV = 'RMW_FASTRTPS_PUBLICATION_MODE'
"""Fast DDS publication mode variable; `grass_node` sets it to ASYNCHRONOUS unless it is set."""

STARTUP_ERRORS = (GrassSimError, ParameterException, NameValidationException)
"""Errors that stop the node at startup with a one-line message (exit code 1)."""


def usage() -> str:
    """Text of `grass_node --help`: how to run it and every parameter with its default."""
    lines = [
        'usage: grass_node [--ros-args [--params-file FILE] [-p NAME:=VALUE] ...]',
        '',
        'Simulates grass trampled by vehicles (grass_sim). Subscribes to the PoseStamped or',
        'Odometry topic of each vehicle; publishes ~/trampling_map (nav_msgs/OccupancyGrid,',
        'transient local), ~/local_trampling_map (the same, volatile, a rolling window),',
        '~/markers (visualization_msgs/MarkerArray) and ~/stats',
        '(std_msgs/String, JSON). Without --params-file the installed default file is loaded',
        f'({params.default_params_file() or "not installed"}).',
        '',
        'parameters (read-only ones marked *; vehicles.<name>.* shown for "tank"):',
    ]
    for p in params.all_params(['tank']):
        mark = '*' if p.read_only else ' '
        lines.append(f'  {mark} {p.name} = {p.default!r}\n        {p.description}')
    return '\n'.join(lines)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _shutdown_executor(executor: Executor) -> None:
    """Stop the executor and wait until no callback runs any more.

    rclpy 7.1.6's `Executor.shutdown` returns without waiting for running callbacks, so the
    worker pool is also shut down (queued callbacks dropped, running ones awaited) before the
    node's publishers are destroyed under them.
    """
    executor.shutdown(timeout_sec=10.0)
    pool = getattr(executor, '_executor', None)
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def _wants_help(argv: Sequence[str]) -> bool:
    user = list(argv[1:])
    if '--ros-args' in user:
        user = user[:user.index('--ros-args')]
    return '-h' in user or '--help' in user


def with_default_params_file(argv: Sequence[str]) -> list[str]:
    """Return argv with the installed default parameter file first, unless one is given.

    The default file comes first so that `-p` and a user's own `--params-file` still win.
    """
    argv = list(argv)
    path = params.default_params_file()
    if path is None or '--params-file' in argv[1:]:
        return argv
    return argv[:1] + ['--ros-args', '--params-file', str(path), '--'] + argv[1:]


def use_async_publication() -> None:
    """Have Fast DDS deliver from its own thread unless the user chose a mode (call before
    `rclpy.init`). Jazzy's default is synchronous: `publish` of a large MarkerArray then waits
    for the delivery to every subscriber instead of making one copy."""
    os.environ.setdefault(PUBLICATION_MODE_ENV, 'ASYNCHRONOUS')


def check_params_files(argv: Sequence[str]) -> None:
    """Read every `--params-file` of a command line before rclpy does (rcl's parser fails with
    a C-level trace): it must be readable text holding a YAML mapping
    (`grass_sim.io.params_file.load_param_yaml`, the replay's reader too).

    Raises:
        ParameterError: One line naming the file and what is wrong with it.
    """
    for flag, path in zip(argv, argv[1:]):
        if flag == '--params-file':
            load_param_yaml(path)


def rcl_error_line(exc: Exception) -> str:
    """rcl's error text without its C source locations (', at /project/src/...')."""
    text = str(exc).replace('failed to initialize rcl: ', '')
    return re.split(r', at /\S+:\d+', text, maxsplit=1)[0]


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or an external shutdown.

    Args:
        args: Command line including the program name; default `sys.argv`.

    Returns:
        0 on a clean exit; 2 when the command line or a parameter file is bad, 1 when the
        node could not start or failed (one line; the traceback with `--debug` before
        `--ros-args`, or GRASS_SIM_DEBUG=1).
    """
    from grass_sim.ros.node import GrassSimNode, NODE_NAME  # node.py re-exports this main

    argv = list(sys.argv if args is None else args) or ['grass_node']
    if _wants_help(argv):
        print(usage())
        return 0
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    own = argv[1:cut]                      # the program's own arguments, before --ros-args
    debug = debug_wanted(own)
    argv = argv[:1] + [a for a in own if a != '--debug'] + argv[cut:]
    full_argv = with_default_params_file(argv)
    # rclpy's own handlers shut the context down inside the signal handler, under callbacks
    # still running on the executor's threads. Instead, SIGINT and SIGTERM raise
    # KeyboardInterrupt here, and the executor, node and context are shut down in order.
    use_async_publication()
    try:
        check_params_files(full_argv)
        rclpy.init(args=full_argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl raises RCLError for any bad argument
        if debug:
            raise
        line = str(exc) if isinstance(exc, GrassSimError) else rcl_error_line(exc)
        print(f'grass_node: error: {line}', file=sys.stderr)
        return 2
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    signal.signal(signal.SIGINT, _interrupt)       # also when started with SIGINT ignored
    signal.signal(signal.SIGTERM, _interrupt)
    node, executor = None, None
    try:
        if full_argv != argv:
            rclpy.logging.get_logger(NODE_NAME).info(
                f'using the default parameter file {full_argv[3]}')
        node = GrassSimNode()
        executor = SingleThreadedExecutor()   # every callback is short: see `Worker`
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except STARTUP_ERRORS as exc:
        if debug:
            raise
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {exc}')
        return 1
    except Exception as exc:  # noqa: BLE001 - one line for the user, see error_line
        if debug:
            raise
        rclpy.logging.get_logger(NODE_NAME).fatal(error_line('grass_node', exc))
        return 1
    finally:
        if executor is not None:
            _shutdown_executor(executor)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
