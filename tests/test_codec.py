import numpy as np
import pytest

from vla0.recipe import codec as C
from vla0.recipe.codec import ActionCodec, CodecError

LOW = np.array([-1.0, -0.5, 0.0, -2.0, 10.0, -1.0, -1.0])
HIGH = np.array([1.0, 0.5, 3.0, 2.0, 20.0, 1.0, 1.0])


@pytest.mark.parametrize("bins", [250, 1000, 4000])
def test_round_trip_within_half_a_bin(bins):
    codec = ActionCodec(LOW, HIGH, bins)
    rng = np.random.default_rng(bins)
    actions = rng.uniform(LOW, HIGH, size=(8, 7))
    text = codec.encode(actions)
    numbers = [int(x) for x in text.split(" ")]
    assert len(numbers) == 56 and all(0 <= k <= bins for k in numbers)
    assert text == " ".join(text.split())  # single spaces, nothing else
    out = codec.decode(text, horizon=8)
    assert not out.repairs
    half_bin = (HIGH - LOW) / bins / 2
    assert np.all(np.abs(out.actions - actions) <= half_bin + 1e-12)


def test_encoding_is_time_major_and_matches_the_formula():
    codec = ActionCodec([0.0, 0.0], [1.0, 10.0], bins=1000)
    text = codec.encode([[0.0, 10.0], [0.5, 2.5], [1.0, 0.0]])
    assert text == "0 1000 500 250 1000 0"
    np.testing.assert_allclose(codec.decode("0 1000 500 250 1000 0", 3).actions, [[0, 10], [0.5, 2.5], [1, 0]])


def test_too_few_numbers_pad_with_last_step():
    codec = ActionCodec([0, 0], [1, 1], bins=10)
    out = codec.decode("1 2 3 4", horizon=4)
    assert out.repairs == [C.PADDED]
    np.testing.assert_array_equal(out.integers, [[1, 2], [3, 4], [3, 4], [3, 4]])
    assert not out.failed


def test_too_many_numbers_cut():
    codec = ActionCodec([0, 0], [1, 1], bins=10)
    out = codec.decode("1 2 3 4 5 6", horizon=2)
    assert out.repairs == [C.TRUNCATED]
    np.testing.assert_array_equal(out.integers, [[1, 2], [3, 4]])


def test_partial_last_step_dropped_then_padded():
    codec = ActionCodec([0, 0, 0], [1, 1, 1], bins=10)
    out = codec.decode("1 2 3 4 5", horizon=2)
    assert out.repairs == [C.PARTIAL_STEP, C.PADDED]
    np.testing.assert_array_equal(out.integers, [[1, 2, 3], [1, 2, 3]])


def test_stray_characters_ignored_and_reported():
    codec = ActionCodec([0, 0], [1, 1], bins=10)
    out = codec.decode("1, 2;x 3\n4", horizon=2)
    assert out.repairs == [C.STRAY_CHARACTERS]
    np.testing.assert_array_equal(out.integers, [[1, 2], [3, 4]])


def test_out_of_range_integers_are_clamped_into_bounds():
    codec = ActionCodec([-1, -1], [1, 1], bins=100)
    out = codec.decode("150 -3 99999 50", horizon=2)
    assert C.CLAMPED in out.repairs
    np.testing.assert_array_equal(out.integers, [[100, 0], [100, 50]])
    assert np.all(out.actions >= -1) and np.all(out.actions <= 1) and np.isfinite(out.actions).all()


@pytest.mark.parametrize("text", ["", "   ", "no numbers here", "?? ??", "7"])
def test_text_without_a_whole_action_is_a_visible_failure(text):
    codec = ActionCodec([-1, 0], [1, 4], bins=100)
    out = codec.decode(text, horizon=3)
    assert out.failed and C.NO_ACTION in out.repairs
    assert out.actions.shape == (3, 2)
    np.testing.assert_allclose(out.actions, [[0.0, 2.0]] * 3)  # mid-range, not zeros
    assert out.details  # a human-readable reason


def test_random_garbage_never_crashes_and_stays_in_bounds():
    codec = ActionCodec(LOW, HIGH, 1000)
    rng = np.random.default_rng(0)
    alphabet = list("0123456789   -x?\n")
    for _ in range(300):
        text = "".join(rng.choice(alphabet, size=rng.integers(0, 400)))
        out = codec.decode(text, horizon=8)
        assert out.actions.shape == (8, 7)
        assert np.isfinite(out.actions).all()
        assert np.all(out.actions >= LOW - 1e-9) and np.all(out.actions <= HIGH + 1e-9)


@pytest.mark.parametrize(
    "low, high, match",
    [
        ([0, 1], [1, 1], "max <= min"),
        ([0, np.nan], [1, 1], "not finite"),
        ([0, 0], [1, np.inf], "not finite"),
        ([0, 0, 0], [1, 1], "dimensions"),
    ],
)
def test_bad_statistics_rejected_at_construction(low, high, match):
    with pytest.raises(CodecError, match=match):
        ActionCodec(low, high)


def test_bad_actions_rejected_at_encode():
    codec = ActionCodec([0, 0], [1, 1])
    with pytest.raises(CodecError, match="NaN or inf"):
        codec.encode([[0.1, np.nan]])
    with pytest.raises(CodecError, match="shape"):
        codec.encode([[0.1, 0.2, 0.3]])


def test_bins_must_be_positive_integer():
    with pytest.raises(CodecError):
        ActionCodec([0], [1], bins=0)
    with pytest.raises(CodecError):
        ActionCodec([0], [1], bins=2.5)


def test_dict_round_trip():
    codec = ActionCodec(LOW, HIGH, 250)
    again = ActionCodec.from_dict(codec.to_dict())
    assert again.bins == 250 and np.array_equal(again.low, codec.low) and np.array_equal(again.high, codec.high)
