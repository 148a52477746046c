"""The optional groups' cross-validation (tdcr.calib.groups): blocks in recording order and blocks of the workspace."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.fit import fit
from tdcr.calib.groups import select_groups, workspace_blocks
from tdcr.calib.model import CalibratedModel
from tdcr.calib.specs import default_spec

ROBOT = builtin_robot("mosqueda2018")


def _run(n=300, amp=0.012):
    """A run that sweeps the whole workspace again and again (every third of it reaches every region),
    bends from a quarter to all of ``amp``."""
    t = np.linspace(0, 30 * np.pi, n)
    r = 0.25 + 0.75 * np.abs(np.sin(2.3 * t + 0.4))
    return amp * r[:, None] * np.stack([np.sin(t), np.sin(1.3 * t + 2.1), np.sin(0.7 * t + 4.2)], 1)


def test_workspace_blocks_are_the_outer_thirds_of_q():
    rng = np.random.default_rng(0)
    q = rng.normal(0, 1, (600, 3)) * [3e-3, 1e-3, 0.5e-3] + 5e-3
    blocks = workspace_blocks(q)
    assert len(blocks) == 3
    z = (q - q.mean(0)) / q.std(0)
    axis = np.linalg.svd(z - z.mean(0), full_matrices=False)[2][0]
    s = (z - z.mean(0)) @ axis
    radius = np.linalg.norm(z - np.median(z, 0), axis=1)
    for b, score in zip(blocks, (s, -s, radius)):
        assert abs(len(b) - 200) <= 1                         # a third each
        out = np.zeros(len(q), bool)
        out[b] = True
        assert score[out].min() >= score[~out].max()          # everything beyond the rest, nothing inside


def test_a_group_that_matters_beyond_the_data_is_kept_by_the_workspace_blocks_alone():
    """A backbone that stiffens at large bends, fitted without its stiffening: inside the data the
    linear stiffness makes up for it (the recording-order blocks, each reaching the whole workspace,
    gain less than the margin from it), but fitted on the inner two thirds the linear model bends too far
    at the outer third (the workspace blocks gain well over the margin): kept only with those blocks."""
    q = _run()
    truth = CalibratedModel.nominal(ROBOT, length=[0.21], stiffness=[0.05], stiffening=[2.0])
    tip = truth.tip(q) + np.random.default_rng(0).normal(0, 5e-4, q.shape)
    spec = default_spec(ROBOT, extensions=("zero", "gain", "marker", "stiffness", "compression"))
    base = fit(q, tip, ROBOT, spec).model
    cands = ("stiffening", "slack_width")           # the toe: the truth has the spec's fixed one, so it is noise
    kept_rec, rep_rec = select_groups(q, tip, ROBOT, spec, base, cands, schemes=("recording",), margin=0.01)
    kept, rep = select_groups(q, tip, ROBOT, spec, base, cands, margin=0.01)
    assert kept_rec == () and kept == ("stiffening",), (rep_rec, rep)
    g = rep["groups"]["stiffening"]["gain"]
    assert g["recording"] < 0.01 < g["workspace"]
    # the same refits on the same recording-order blocks whether the workspace blocks are there or not
    assert g["recording"] == pytest.approx(rep_rec["groups"]["stiffening"]["gain"]["recording"])
    assert rep["schemes"] == {"recording": 3, "workspace": 3} and rep["blocks"] == 6
    assert max(rep["groups"]["slack_width"]["gain"].values()) < 0.01


def test_a_group_that_is_noise_is_dropped_by_both_kinds_of_block():
    """The truth has no toe beyond the spec's fixed one and no friction (directions given): freeing either
    only fits the training noise, neither kind of block gains from it."""
    q = _run(240)
    truth = CalibratedModel.nominal(ROBOT, length=[0.21], stiffness=[0.05])
    d = truth.history_from_sequence(q)
    tip = truth.tip(q, d) + np.random.default_rng(1).normal(0, 3e-4, q.shape)
    spec = default_spec(ROBOT)
    base = fit(q, tip, ROBOT, spec, direction=d).model
    kept, rep = select_groups(q, tip, ROBOT, spec, base, ("slack_width", "friction"), direction=d)
    assert kept == (), rep
    for g in ("slack_width", "friction"):
        assert max(rep["groups"][g]["gain"].values()) < 0.005, rep["groups"][g]


def test_select_groups_names_a_bad_scheme():
    q = _run(60)
    spec = default_spec(ROBOT)
    base = CalibratedModel.nominal(ROBOT)
    with pytest.raises(ValueError, match="schemes must be some of"):
        select_groups(q, base.tip(q), ROBOT, spec, base, ("slack_width",), schemes=("random",))
