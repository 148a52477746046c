"""Robot descriptions: TOML round trip and clear errors for bad files."""

import math

import numpy as np
import pytest
from tdcr.calib import FileFormatError, InputError, Robot, Segment, builtin_robot, load_robot, save_robot
from tdcr.calib import kinematics as K


def test_seed_robot_matches_the_paper():
    r = builtin_robot("mosqueda2018")
    (seg,) = r.segments
    assert (seg.length, seg.n_sections, seg.disk_diameter) == (0.22, 7, 0.08)
    np.testing.assert_allclose(np.degrees(seg.tendon_angles), [90, 210, 330])
    assert (r.actuators.stroke, r.actuators.speed) == (0.150, 0.0057)
    assert r.tip_marker.name == "tip" and r.tip_marker.s == pytest.approx(0.22)
    # the seed's test bend (kappa = 1/0.14, phi = 0) must be inside the actuators' stroke
    q = K.displacements_from_arcs([1 / 0.14], [0.0], [0.22], r)
    assert np.all(np.abs(q) < r.actuators.stroke)


def test_toml_round_trip(tmp_path):
    r = builtin_robot()
    save_robot(r, tmp_path / "r.toml")
    r2 = load_robot(tmp_path / "r.toml")
    # angles are degrees in the file: equal to rounding
    np.testing.assert_allclose(r2.segments[0].tendon_angles, r.segments[0].tendon_angles, rtol=1e-15)
    assert r2.markers == r.markers and r2.actuators == r.actuators
    save_robot(r2, tmp_path / "r2.toml")
    assert load_robot(tmp_path / "r2.toml") == r2


def write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


GOOD_SEGMENT = "[[segments]]\nlength_m = 0.2\ntendon_offset_m = 0.03\n"


@pytest.mark.parametrize("text, field, expected", [
    ("name = 'x'\n" + GOOD_SEGMENT + "colour = 1\n", "segments[0]", "unknown key"),
    ("name = 'x'\nfoo = 1\n" + GOOD_SEGMENT, "bad.toml", "unknown key"),
    ("name = 'x'\n[[segments]]\nlength_m = -0.2\ntendon_offset_m = 0.03\n", "segments[0].length_m", "> 0"),
    ("name = 'x'\n[[segments]]\nlength_m = 0.2\ntendon_offset_m = 0\n", "segments[0].tendon_offset_m", "> 0"),
    ("name = 'x'\n[[segments]]\nlength_m = 0.2\n", "segments[0].tendon_offset_m", "missing"),
    ("name = 'x'\n[[segments]]\nlength_m = '0.2'\ntendon_offset_m = 0.03\n", "segments[0].length_m", "number"),
    ("name = 'x'\n" + GOOD_SEGMENT + "tendon_angles_deg = [0, 90]\n", "tendon_angles_deg", ">= 3"),
    # a marker's appearance keys (hsv_ranges, aruco_id, ...) are checked by tdcr.control.robots.open_robot:
    # tests/test_aruco.py::test_bad_appearance_names_file_and_field
    ("name = 'x'\n" + GOOD_SEGMENT + "[[markers]]\nname = 'a'\ns_m = 0.5\n", "markers[0]", "beyond"),
    ("name = 'x'\nsegments = [", "bad.toml", "not valid TOML"),
    ("name = 'x'\n", "segments", "at least one"),
])
def test_bad_robot_files_name_file_and_field(tmp_path, text, field, expected):
    with pytest.raises(FileFormatError) as e:
        load_robot(write(tmp_path, text))
    msg = str(e.value)
    assert "bad.toml" in msg and field in msg and expected in msg
    assert isinstance(e.value, ValueError)


def test_missing_robot_file_lists_builtins(tmp_path):
    with pytest.raises(FileFormatError, match="mosqueda2018"):
        load_robot(tmp_path / "nope.toml")


def test_dataclass_validation():
    with pytest.raises(InputError, match="d must be > 0"):
        Segment(length=0.2, tendon_offset=-1, tendon_angles=(0, 2, 4))
    with pytest.raises(InputError, match=">= 3 tendons"):
        Segment(length=0.2, tendon_offset=0.01, tendon_angles=(0, 2))
    r = Robot("two", (Segment(0.1, 0.01, (0, 2, 4)), Segment(0.1, 0.01, (1, 3, 5))))
    np.testing.assert_allclose(r.rest_lengths, [0.1] * 3 + [0.2] * 3)
    assert r.n_tendons == 6 and list(r.tendon_segment) == [0, 0, 0, 1, 1, 1]
    assert math.isclose(r.length, 0.2)
