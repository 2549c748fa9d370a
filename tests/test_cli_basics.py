import subprocess
import sys

from needlect import __version__
from needlect.cli import main


def test_version(capsys):
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_exit_codes(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "exit codes" in out and "3" in out


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_module_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", "--version"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"needlect {__version__}"


def test_calibrating_a_plain_study_imports_neither_pydicom_nor_scipy(small_sweep, tmp_path):
    """The start-up budget (issue 5): a study of plain uncompressed files is read by
    needlect.dicomraw and fitted with needlect.tdist, so `calibrate` does not pay for importing
    pydicom (its decoder plugins) or scipy.special (a fifth of the run each, here).  (The bundled
    demo study is JPEG-LS compressed, so it does import pydicom.)"""
    study = small_sweep.root
    code = (
        "import sys; from needlect.cli import main; "
        f"rc = main(['calibrate', {str(study)!r}, '--out', {str(tmp_path)!r}, '--jobs', '1']); "
        "print(rc, sorted(m for m in ('pydicom', 'scipy', 'skimage', 'rerun') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout + out.stderr
