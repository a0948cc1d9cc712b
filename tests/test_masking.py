import numpy as np
from conftest import random_sample

from vla0.config import MaskingConfig
from vla0.recipe.chat import IGNORE
from vla0.recipe.masking import mask_action_tokens


def test_masking_statistics_over_many_draws():
    rng = np.random.default_rng(0)
    cfg = MaskingConfig()
    n, draws = 200, 4000
    untouched, fractions = 0, []
    for _ in range(draws):
        ids = np.arange(300)
        labels = ids.copy()
        pos = mask_action_tokens(ids, labels, 50, n, -7, cfg, rng)
        if pos.size == 0:
            untouched += 1  # includes the rare masked draw with int(n * p) == 0
        else:
            assert np.all((pos >= 50) & (pos < 50 + n))
            assert len(set(pos.tolist())) == pos.size  # without replacement
            fractions.append(pos.size / n)
        assert np.all(ids[pos] == -7) and np.all(labels[pos] == IGNORE)
        other = np.setdiff1d(np.arange(300), pos)
        assert np.array_equal(ids[other], other) and np.array_equal(labels[other], other)
    share = untouched / draws
    assert 0.08 < share < 0.13  # p_unmasked = 0.1, plus p < 1/n
    f = np.array(fractions)
    assert f.max() <= 0.4
    # Uniform(0, 0.4): mean 0.2, quartiles 0.1 / 0.3
    assert abs(f.mean() - 0.2) < 0.01
    assert abs(np.quantile(f, 0.25) - 0.1) < 0.015 and abs(np.quantile(f, 0.75) - 0.3) < 0.015


def test_masking_off_changes_nothing():
    rng = np.random.default_rng(0)
    ids = np.arange(100)
    for _ in range(50):
        assert mask_action_tokens(ids, ids.copy(), 0, 100, -1, MaskingConfig(enabled=False), rng).size == 0
    assert np.array_equal(ids, np.arange(100))


def test_masked_training_sample_has_question_marks_outside_the_loss(tiny_model):
    rng = np.random.default_rng(3)
    s = random_sample(rng)
    clean = tiny_model.encode(s, train=False)
    q = tiny_model.tokenizer.encode("?", add_special_tokens=False)[0]
    seen_masked = False
    for seed in range(20):
        f = tiny_model.encode(s, train=True, rng=np.random.default_rng(seed))
        assert len(f["input_ids"]) == len(clean["input_ids"])
        changed = np.flatnonzero(f["input_ids"] != clean["input_ids"])
        action = np.flatnonzero(clean["labels"] != IGNORE)[:-1]  # action tokens, not end-of-turn
        assert set(changed) <= set(action)
        assert np.all(f["input_ids"][changed] == q) and np.all(f["labels"][changed] == IGNORE)
        kept = np.setdiff1d(action, changed)
        assert np.array_equal(f["labels"][kept], clean["labels"][kept])
        seen_masked |= changed.size > 0
    assert seen_masked
