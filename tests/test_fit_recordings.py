"""``tdcr fit`` reads recordings: a recording or session folder gives its settled (q, tip) holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tdcr.control.cli import main
from tdcr.control.recording import read_csv_table
from tdcr.control.run import recorded_pairs, settled_means

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo_session"


def test_a_recordings_pairs_are_its_holds_and_agree_with_its_truth():
    q, tip, labels = recorded_pairs(DEMO / "excitation")
    assert set(labels) == {"excitation"} and len(q) == len(tip) > 8
    # the same holds from the truth: the tracked tip is within the vision error of the true tip
    import json
    meta = json.loads((DEMO / "excitation" / "recording.json").read_text())
    cols, truth, _ = read_csv_table(DEMO / "excitation" / "truth.csv")
    acols, act, _ = read_csv_table(DEMO / "excitation" / "actuators.csv")
    n = q.shape[1]
    # (the holds ended once settled: the last one's end is the recorded samples_end_s)
    q_true_holds, tip_true = settled_means(meta["samples_t_s"], truth[:, 0], act[:, 1 + n:1 + 2 * n],
                                           truth[:, 1:4], np.ones(len(truth), bool), t_end=meta.get("samples_end_s"))
    assert len(tip_true) >= len(tip)
    # pair holds by their encoder readings (a hold with lost tracking is skipped in the tracked set)
    k = [int(np.argmin(np.linalg.norm(q_true_holds - qi, axis=1))) for qi in q]
    np.testing.assert_allclose(q, q_true_holds[k], atol=1e-6)
    err = np.linalg.norm(tip - tip_true[k], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.5e-3


def test_a_session_folder_gives_every_tracked_run():
    q, tip, labels = recorded_pairs(DEMO)
    assert {"excitation", "closed_loop"} <= set(labels)
    q_exc, _, _ = recorded_pairs(DEMO / "excitation")
    assert labels.count("excitation") == len(q_exc)


def test_tdcr_fit_on_a_recording_beats_the_nominal_model(tmp_path, capsys):
    out = tmp_path / "fit.json"
    assert main(["fit", str(DEMO), "--robot", "mosqueda2018", "--out", str(out)]) == 0
    import json
    res = json.loads(out.read_text())
    assert res["test"]["rmse"] < 0.1 * res["test_start"]["rmse"]      # 0.17 mm against 9.2 mm on the demo


def test_a_folder_that_is_no_recording_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["fit", str(tmp_path / "empty"), "--robot", "mosqueda2018", "--out", str(tmp_path / "f.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "recording" in err[0] and str(tmp_path / "empty") in err[0]
