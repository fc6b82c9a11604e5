import subprocess
import sys

from lqmpc.cli import SUBCOMMAND_MODULES, build_parser


def test_help_lists_every_subcommand():
    text = build_parser().format_help()
    import importlib

    for modname in SUBCOMMAND_MODULES:
        assert importlib.import_module(modname).COMMAND in text


def test_console_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "lqmpc", "--help"], capture_output=True, text=True, check=True
    )
    assert "usage: lqmpc" in out.stdout
