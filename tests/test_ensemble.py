import numpy as np
import pytest

from vla0.errors import UserError
from vla0.recipe.ensemble import ActionEnsembler, EnsembleConfig


def chunk(values):
    return np.array(values, dtype=float)[:, None]  # [H, 1]


def test_v1_execute_steps_1_by_hand():
    ens = ActionEnsembler(EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8))
    assert ens.add(chunk([1, 2, 3])).tolist() == [[1.0]]
    # chunk A now [2, 3]; new B [10, 20, 30]: step 0 = (1*10 + 0.5*2) / 1.5
    np.testing.assert_allclose(ens.add(chunk([10, 20, 30])), [[(10 + 0.5 * 2) / 1.5]])
    # A [3], B [20, 30], C [100, ...]: (1*100 + 0.5*20 + 0.5*3) / 2
    np.testing.assert_allclose(ens.add(chunk([100, 200, 300])), [[(100 + 10 + 1.5) / 2]])
    # A expires (no steps left): B [30], C [200, 300], D
    np.testing.assert_allclose(ens.add(chunk([7, 7, 7])), [[(7 + 0.5 * 200 + 0.5 * 30) / 2]])
    assert len(ens.chunks) == 3


def test_v2_weights_decay_with_age():
    ens = ActionEnsembler(EnsembleConfig(mode="v2", execute_steps=1, decay=0.5))
    ens.add(chunk([0, 0, 0, 0]))
    ens.add(chunk([4, 4, 4, 4]))
    out = ens.add(chunk([8, 8, 8, 8]))
    np.testing.assert_allclose(out, [[(8 * 1 + 4 * 0.5 + 0 * 0.25) / 1.75]])


def test_execute_steps_greater_than_one_returns_several_steps():
    ens = ActionEnsembler(EnsembleConfig(mode="v1", execute_steps=2))
    np.testing.assert_allclose(ens.add(chunk([1, 2, 3, 4])), [[1], [2]])
    # old chunk drops 2 steps -> [3, 4]; new [10, 20, 30, 40]
    np.testing.assert_allclose(ens.add(chunk([10, 20, 30, 40])), [[(10 + 1.5) / 1.5], [(20 + 2) / 1.5]])


def test_execute_steps_at_least_h_means_no_ensembling():
    ens = ActionEnsembler(EnsembleConfig(mode="v1", execute_steps=3))
    ens.add(chunk([1, 2, 3]))
    np.testing.assert_allclose(ens.add(chunk([10, 20, 30])), [[10], [20], [30]])
    assert len(ens.chunks) == 1


def test_max_chunks_keeps_only_the_newest():
    ens = ActionEnsembler(EnsembleConfig(mode="v1", execute_steps=1, max_chunks=2))
    for v in (100, 10, 1):
        out = ens.add(chunk([v] * 8))
    assert len(ens.chunks) == 2
    np.testing.assert_allclose(out, [[(1 + 0.5 * 10) / 1.5]])  # 100 dropped


def test_fewer_than_e_chunks_averages_what_is_there():
    ens = ActionEnsembler(EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8))
    ens.add(chunk([2, 2, 2, 2, 2, 2, 2, 2]))
    np.testing.assert_allclose(ens.add(chunk([5] * 8)), [[(5 + 1) / 1.5]])


def test_act_weights_favour_the_oldest():
    ens = ActionEnsembler(EnsembleConfig(mode="act", execute_steps=1, act_k=0.5))
    ens.add(chunk([0, 0, 0]))
    out = ens.add(chunk([1, 1, 1]))
    w_old, w_new = 1.0, np.exp(-0.5)
    np.testing.assert_allclose(out, [[w_new / (w_old + w_new)]])


def test_none_mode_and_reset():
    ens = ActionEnsembler(EnsembleConfig(mode="none"))
    ens.add(chunk([1, 1]))
    np.testing.assert_allclose(ens.add(chunk([3, 3])), [[3]])
    ens.reset()
    assert ens.chunks == []


def test_bad_config_rejected():
    with pytest.raises(UserError, match="^ensemble mode must be one of none, v1, v2, act; got 'mean'$"):
        EnsembleConfig(mode="mean")
    with pytest.raises(ValueError):
        EnsembleConfig(execute_steps=0)
