import json

import numpy as np
import pytest

from lqmpc.cli import SUBCOMMAND_MODULES, main
from lqmpc.cli.lqr_report import COMMAND
from lqmpc.lqr import lqr_case_study, two_state_example


def test_registered_in_cli():
    assert "lqmpc.cli.lqr_report" in SUBCOMMAND_MODULES
    assert COMMAND == "lqr-report"


def test_cli_prints_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["lqr-report", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "model DARE: stabilizing S_hat" in text
    assert "lqr_report.json" in text
    data = json.loads((out / "lqr_report.json").read_text())
    rows = {r["quantity"]: r for r in data["scalar"]}
    # the paper's numbers (section "Assumption in the LQR case")
    expected = {
        "S (true system)": 2.0,
        "K_star": 0.5,
        "T_hat": -5.0,
        "N_hat": -2.0,
        "R_hat": 2.0,
        "model DARE: non-stabilizing S_hat": 2.0,
        "  A_hat - B_hat K_star": 1.5,
        "model DARE: stabilizing S_hat": 7.0,
        "  K_hat": 4.0 / 3.0,
        "  A_hat - B_hat K_hat": 2.0 / 3.0,
    }
    for name, value in expected.items():
        assert rows[name]["paper"] == pytest.approx(value)
        assert rows[name]["computed"] == pytest.approx(value, abs=1e-9)
        assert rows[name]["abs_error"] <= 1e-9


def test_two_state_example_rotation():
    two = lqr_case_study()["two_state"]
    assert min(two["W_hat_eigvals"]) < 0  # economic: L_hat indefinite
    assert two["lmi_feasible"]
    eig = np.linalg.eigvalsh(np.array(two["rotated"]))
    assert eig.min() > 1e-6
    assert two["stabilizing model DARE solution is S"]
    assert two["rho(A_hat - B_hat K_star)"] < 1
    assert two["max |K_N - K_star| over N = 1..20"] < 1e-9
    assert two_state_example().A.shape == (2, 2)


def test_default_out_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["lqr-report"]) == 0
    assert (tmp_path / "results" / "lqr" / "lqr_report.json").is_file()


def test_docstring_examples():
    import doctest

    import lqmpc.cli.lqr_report
    import lqmpc.lqr.case_study

    result = doctest.testmod(lqmpc.lqr.case_study)
    assert result.attempted >= 3
    assert result.failed == 0
    result = doctest.testmod(lqmpc.cli.lqr_report)
    assert result.attempted >= 1
    assert result.failed == 0
