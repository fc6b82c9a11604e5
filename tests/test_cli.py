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


def test_reproduce_dispatches_both_examples():
    parser = build_parser()
    lin = parser.parse_args(["reproduce", "linear", "--steps", "10"])
    assert lin.example == "linear" and lin.steps == 10
    evap = parser.parse_args(["reproduce", "evaporator", "--w", "100", "--seeds", "0..4"])
    assert evap.example == "evaporator" and evap.w == 100.0 and evap.seeds == [0, 1, 2, 3, 4]
