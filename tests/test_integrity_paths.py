"""Paths a user gives are theirs: relative ones resolve where they typed them, and the
committed APLC design is not overwritten by a redesign."""
import hashlib
import subprocess
from pathlib import Path

import pytest

from eclips_analysis import aplc_design
from test_integrity_bags import write_command_run

ROOT = Path(__file__).resolve().parents[1]


def eclips(*args, cwd):
    return subprocess.run([str(ROOT / "eclips"), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_eclips_exec_runs_in_the_callers_folder(tmp_path):
    result = eclips("exec", "python", "-c", "import os; print(os.getcwd())", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == str(tmp_path)


def test_eclips_exec_analyses_a_bag_given_by_a_relative_path(tmp_path):
    write_command_run(tmp_path / "run")
    result = eclips("exec", "python", "-m", "eclips_analysis.analyze", "run", "-o", "out", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "report.md").is_file()


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def fake_solver(monkeypatch):
    """The LP takes minutes: a stand-in design, enough to see where it is written."""
    _, apodizer, info = aplc_design.load_design()
    design = {**aplc_design.AplcSpec().__dict__, **info, "apodizer": apodizer * 0.5}
    monkeypatch.setattr(aplc_design, "design_aplc", lambda spec: design)


def test_a_forced_redesign_writes_in_the_current_folder_not_the_committed_file(tmp_path, monkeypatch,
                                                                              fake_solver):
    committed = digest(aplc_design.DEFAULT_DESIGN_PATH)
    monkeypatch.chdir(tmp_path)
    assert aplc_design.design_main(["--force"]) == Path(aplc_design.DEFAULT_DESIGN_PATH.name)
    assert (tmp_path / aplc_design.DEFAULT_DESIGN_PATH.name).is_file()
    assert digest(aplc_design.DEFAULT_DESIGN_PATH) == committed


def test_the_committed_design_is_replaced_only_when_named_by_its_flag(tmp_path, fake_solver, capsys):
    committed = digest(aplc_design.DEFAULT_DESIGN_PATH)
    with pytest.raises(SystemExit):
        aplc_design.design_main(["--force", "--output", str(aplc_design.DEFAULT_DESIGN_PATH)])
    assert "--replace-committed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        aplc_design.design_main(["--replace-committed", "--output", str(tmp_path / "x.npz")])
    assert digest(aplc_design.DEFAULT_DESIGN_PATH) == committed
