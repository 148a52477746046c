"""Tip-data files: the generic CSV round trip, errors naming file, line and column,
the two public datasets' loaders (on small files written here and on the real
files read in place) and format detection."""

from pathlib import Path

import numpy as np
import pytest
from conftest import DATA
from tdcr.calib.exceptions import FileFormatError
from tdcr.calib.tipdata import TipData, directions_from_sequence, load_any, load_armlab, load_csv, load_opencr, save_csv

ARMLAB = DATA / "armlab-tdcr" / "Dataset.txt"
OPENCR = DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_{}.csv"
needs_data = pytest.mark.skipif(not ARMLAB.is_file() or not Path(str(OPENCR).format("train")).is_file(),
                                reason=f"real datasets not found beside the checkout ({DATA})")


def test_generic_csv_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    for labels in (None, tuple(f"pattern {k}" for k in range(7))):
        data = TipData(rng.normal(0, 0.01, (7, 4)), rng.normal(0, 0.1, (7, 3)), labels)
        save_csv(data, tmp_path / "d.csv")
        header = (tmp_path / "d.csv").read_text().splitlines()[0]
        assert header == "q0_m,q1_m,q2_m,q3_m,x_m,y_m,z_m" + (",label" if labels else "")
        back = load_csv(tmp_path / "d.csv")
        np.testing.assert_array_equal(back.q, data.q)
        np.testing.assert_array_equal(back.tip, data.tip)
        assert back.labels == data.labels


@pytest.mark.parametrize("bad,field", [("nan", "q1_m"), ("abc", "q1_m"), ("inf", "q1_m")])
def test_generic_csv_rejects_non_numbers_with_line_and_column(tmp_path, bad, field):
    p = tmp_path / "d.csv"
    p.write_text(f"q0_m,q1_m,q2_m,x_m,y_m,z_m\n0,0,0,0,0,0.1\n0,{bad},0,0,0,0.1\n")
    with pytest.raises(FileFormatError) as e:
        load_csv(p)
    assert e.value.line == 3 and e.value.field == field and str(p) in str(e.value)


def test_generic_csv_rejects_a_wrong_header_and_short_rows(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("q0,q1,x,y,z\n0,0,0,0,0\n")
    with pytest.raises(FileFormatError, match="header"):
        load_csv(p)
    p.write_text("q0_m,q1_m,q2_m,x_m,y_m,z_m\n0,0,0,0,0\n")
    with pytest.raises(FileFormatError, match="expected 6 columns") as e:
        load_csv(p)
    assert e.value.line == 2


def test_armlab_loader_units_and_errors(tmp_path):
    p = tmp_path / "Dataset.txt"
    p.write_text("0,0,1,-43.06682,-144.2242,276.5916\n100,0,7,1,2,3\n")
    d = load_armlab(p)
    np.testing.assert_allclose(d.q, [[0, 0, 1e-4], [1e-2, 0, 7e-4]])        # 100 steps = 10 mm
    np.testing.assert_allclose(d.tip[0], [-0.04306682, -0.1442242, 0.2765916])
    p.write_text("0,0,1,1,2,3\n0,NaN,1,1,2,3\n")
    with pytest.raises(FileFormatError) as e:
        load_armlab(p)
    assert e.value.line == 2 and e.value.field == "a2"
    p.write_text("0,0,101,1,2,3\n")
    with pytest.raises(FileFormatError, match="0..100"):
        load_armlab(p)


def test_opencr_loader_units_labels_and_settled(tmp_path):
    p = tmp_path / "x_train.csv"
    servo = ",".join(f"servo_{i}_mm" for i in (4, 3, 9, 5, 2, 8, 6, 1, 7))
    p.write_text(f"timestamp,pattern_label,{servo},tip_x,tip_y,tip_z\n"
                 "1.0,a_pull," + ",".join(["-10"] * 9) + ",1,2,194.5\n"
                 "1.5,a_pull_hold,2.5," + ",".join(["-10"] * 8) + ",-30,2,190\n")
    d = load_opencr(p)
    assert d.q.shape == (2, 9) and d.labels == ("a_pull", "a_pull_hold")
    np.testing.assert_allclose(d.q[1, :2], [2.5e-3, -1e-2])
    np.testing.assert_allclose(d.tip[0], [1e-3, 2e-3, 0.1945])
    assert len(load_opencr(p, settled_only=True)) == 1
    p.write_text(p.read_text().replace("-30", "x"))
    with pytest.raises(FileFormatError) as e:
        load_opencr(p)
    assert e.value.line == 3 and e.value.field == "tip_x"


def test_load_any_detects_formats_and_prefixes(tmp_path):
    rng = np.random.default_rng(1)
    save_csv(TipData(rng.normal(size=(3, 3)), rng.normal(size=(3, 3))), tmp_path / "g.csv")
    (tmp_path / "a.txt").write_text("0,0,1,1,2,3\n")
    assert load_any(tmp_path / "g.csv").n_tendons == 3
    assert load_any(tmp_path / "a.txt").q[0, 2] == pytest.approx(1e-4)
    assert load_any(f"armlab:{tmp_path / 'a.txt'}").q[0, 2] == pytest.approx(1e-4)
    (tmp_path / "bad.csv").write_text("hello,world\n")
    with pytest.raises(FileFormatError, match="unrecognised format"):
        load_any(tmp_path / "bad.csv")


def test_directions_keep_the_last_move_of_a_held_tendon():
    q = np.array([[0, 0], [1, 0], [1, 0], [0.5, 1], [0.5, 1]], dtype=float)
    np.testing.assert_array_equal(directions_from_sequence(q), [[0, 0], [1, 0], [1, 0], [-1, 1], [-1, 1]])


def test_subset_keeps_order_and_directions_of_the_full_sequence():
    q = np.array([[0.0], [1.0], [0.0], [2.0]])
    d = TipData(q, np.zeros((4, 3)))
    s = d.subset(np.array([3, 2]))
    np.testing.assert_array_equal(s.q[:, 0], [0.0, 2.0])                   # sorted back to recording order
    np.testing.assert_array_equal(s.direction[:, 0], [-1.0, 1.0])


@needs_data
def test_real_datasets_load_in_place_as_documented():
    a = load_armlab(ARMLAB)
    assert a.q.shape == (30000, 3) and a.q.min() == 0 and a.q.max() == pytest.approx(0.01)
    assert np.all(np.min(a.q, axis=1) == 0)               # README: at least one cable at 0 in every row
    tr, va = load_opencr(str(OPENCR).format("train")), load_opencr(str(OPENCR).format("val"))
    assert (len(tr), len(va)) == (1620, 443) and tr.n_tendons == 9
    assert tr.q.min() == pytest.approx(-0.010, abs=1e-4)  # released tendons read about -10 mm
    assert 0.18 < np.median(tr.tip[:, 2]) < 0.2           # tip z of a 186.5 mm robot + 8 mm marker, in m
