"""The `gefu-sim` command. Each subcommand parses its arguments in the module of its group
and calls one function of the package; user-caused errors become one line on stderr and
exit code 2.

  sensors   events, demo, scenarios, render
  data      collect, dataset build|info|show
  models    train, evaluate-offline
  driving   evaluate, compare, policies, baseline train
  study     reproduce, report, sweep, bench, realism
"""

from __future__ import annotations

import argparse
import errno
import sys

from gefu_sim import __version__
from gefu_sim.cli import data, driving, models, sensors, study
from gefu_sim.cli.common import Parser
from gefu_sim.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="gefu-sim",
        description="Closed-loop and open-loop evaluation of GEFU event-camera steering models on highway-env.",
    )
    parser.add_argument("--version", action="version", version=f"gefu-sim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in (sensors, data, models, driving, study):
        group.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"gefu-sim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gefu-sim: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        # A path that cannot be read or written (a file where a folder is needed, no permission,
        # a full disk): the OS names the file; the atomic writers leave nothing half-written.
        # Any other OSError (a dead worker's broken pipe, an HDF5 read deep in training) is a
        # fault, not bad input, and keeps its traceback.
        if not exc.filename and exc.errno != errno.ENOSPC:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"gefu-sim: error: {where}{exc.strerror or exc}; check the path and its folders", file=sys.stderr)
        return 2
