"""The `shelfscan` command: a thin shell over the library. Known errors -> one line, exit code 2."""

from __future__ import annotations

import sys

from shelfscan.cli.commands import EXIT_INPUT
from shelfscan.cli.parser import build_parser
from shelfscan.errors import ShelfscanError


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # ROS 2's own arguments follow --ros-args; rosrun/roslaunch append remappings (name:=value,
    # __name:=...) that are ROS 1's, not ours
    ros_args = argv[argv.index("--ros-args") :] if "--ros-args" in argv else []
    argv = argv[: len(argv) - len(ros_args)]
    args = build_parser().parse_args([a for a in argv if ":=" not in a])
    args.ros_args = ros_args
    try:
        return args.func(args)
    except ShelfscanError as err:
        print(f"shelfscan: error: {err}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("shelfscan: interrupted", file=sys.stderr)
        return 130
