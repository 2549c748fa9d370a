"""``needlect compensate`` as a user meets it: θ_r checked for sense, taken from a
calibration.json, the placeholder robot said, values rounded to what they mean."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from needlect.app.cli import main
from needlect.errors import EXIT_INVALID_INPUT

TARGET = ["--target-d", "10", "20", "30", "15", "-5"]


@pytest.mark.parametrize("theta", ["90", "-90", "120", "-400"])
def test_theta_r_of_90_degrees_or_more_is_refused(
    theta: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["compensate", "--theta-r", theta, *TARGET]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"needlect compensate: error: θ_r = {float(theta):g}°")
    assert "magnitude must be below 90°" in err


def test_an_implausible_theta_r_is_warned_of(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compensate", "--theta-r", "60", *TARGET]) == 0
    captured = capsys.readouterr()
    assert "warning: θ_r = 60° is beyond ±45°" in captured.err
    assert main(["compensate", "--theta-r", "-44", *TARGET]) == 0
    assert "warning" not in capsys.readouterr().err


def test_the_placeholder_robot_is_said_and_values_are_rounded(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """θ_r = 30° goes through radians and back (29.999999999999996): the JSON says 30 and the
    text prints mm and degrees to two decimals, and both say the robot is the placeholder."""
    assert main(["compensate", "--theta-r", "30", *TARGET, "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["theta_r_deg"] == 30.0 and doc["target_d"]["phi_a_deg"] == 15.0
    assert doc["robot_placeholder"] is True
    assert "999999" not in json.dumps(doc) and "000000001" not in json.dumps(doc)
    assert main(["compensate", "--theta-r", "30", *TARGET]) == 0
    out = capsys.readouterr().out
    assert out.startswith("θ_r = +30°\nrobot: needlect/data/zerobot.toml\n")
    assert "placeholders until measured on the real robot" in out
    assert "doctor       10.00     20.00     30.00    15.00    -5.00" in out
    assert "999" not in out


def test_a_value_that_rounds_to_zero_is_printed_without_a_sign(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The home target straight down: every posture angle is 0 in both frames (a rotation about
    the vertical leaves a vertical needle vertical), and is printed as 0.00, not -0.00."""
    assert main(["compensate", "--theta-r", "10", "--target-d", "0", "0", "0", "0", "0"]) == 0
    out = capsys.readouterr().out
    assert "-0.00" not in out
    world = next(line for line in out.splitlines() if line.startswith("world"))
    assert world.split()[4:] == ["0.00", "0.00"]


def test_a_measured_robot_is_not_called_a_placeholder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from importlib import resources

    robot = tmp_path / "measured.toml"
    robot.write_text(resources.files("needlect").joinpath("data/zerobot.toml").read_text())
    assert main(["compensate", "--theta-r", "-10", *TARGET, "--robot", str(robot)]) == 0
    assert "placeholder" not in capsys.readouterr().out
    assert (
        main(["compensate", "--theta-r", "-10", *TARGET, "--robot", str(robot), "--json", "-"]) == 0
    )
    assert json.loads(capsys.readouterr().out)["robot_placeholder"] is False


def test_theta_r_from_a_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "calibration.json"
    doc = {"kind": "offset-sweep", "theta_r_deg": -10.0779876, "ok": True}
    cal.write_text(json.dumps({**doc, "theta_r_ci95_deg": [-10.11, -10.046]}))
    assert main(["compensate", "--calibration", str(cal), *TARGET, "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["theta_r_deg"] == -10.0779876
    assert main(["compensate", "--calibration", str(cal), *TARGET]) == 0
    out = capsys.readouterr().out
    # to the thousandth its interval is printed to, as `needlect calibrate` prints it
    assert out.startswith(f"θ_r = -10.078°   (from {cal}, 95% CI [-10.110°, -10.046°])\n")
    # a calibration without θ_r says why; both sources at once, or neither, are refused
    cal.write_text(json.dumps({"kind": "offset-sweep", "theta_r_deg": None, "fit_error": "x"}))
    assert main(["compensate", "--calibration", str(cal), *TARGET]) == EXIT_INVALID_INPUT
    assert "the calibration gives no θ_r: x" in capsys.readouterr().err
    cal.write_text(json.dumps({"kind": "position-check"}))
    assert main(["compensate", "--calibration", str(cal), *TARGET]) == EXIT_INVALID_INPUT
    assert "not a calibration.json" in capsys.readouterr().err
    both = ["compensate", "--calibration", str(cal), "--theta-r", "1", *TARGET]
    assert main(both) == EXIT_INVALID_INPUT
    assert "not allowed with argument" in capsys.readouterr().err
    assert main(["compensate", *TARGET]) == EXIT_INVALID_INPUT
    assert "one of the arguments --theta-r --calibration is required" in capsys.readouterr().err
