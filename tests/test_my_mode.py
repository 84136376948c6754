"""What every memory mode must do, checked on yours: `python -m pytest tests/test_my_mode.py --mode MODE`.

Without --mode it checks the built-in modes. A mode is a name both window functions of buffers.py answer for;
these tests feed a real MultiTaskBuffer synthetic rounds (inference and RL-only episodes, returns that vary, a
clock that runs) and check the weights it gets, the batches it draws, its checkpoint, and a run of pearl.py.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import buffers  # noqa: E402
import pearl  # noqa: E402

BUILT_IN = (*buffers.MEMORY_MODES, "last-3")


def pytest_generate_tests(metafunc):
    if "mode" in metafunc.fixturenames:
        metafunc.parametrize("mode", metafunc.config.getoption("mode") or BUILT_IN)


def fed(mode, rounds, every=16, T=10, iterations=200):
    """A 2-task buffer; task 0 gets `rounds` rounds, one every `every` iterations, of 2 inference and 1 RL-only
    episodes, the first round's returns all 0 (as early on a sparse task), then rising and falling; task 1 stays
    empty."""
    buf = buffers.MultiTaskBuffer(2, memory=mode)
    for k in range(rounds):
        buf.set_clock(k * every, iterations)
        buf.start_collection(0)
        for i, for_inference in enumerate((True, True, False)):
            reward = np.full(T, np.sin(k + i) if k else 0.0, np.float32)
            buf.add_trajectory(0, {"obs": np.full((T, 1), k, np.float32), "reward": reward}, for_inference)
    buf.set_clock(rounds * every - 1, iterations)
    return buf


def weights(mode, buf):
    history = buf.tasks[0].history(buf.clock)
    return history, buffers.inference_window(mode, history), buffers.rl_window(mode, history)


@pytest.mark.parametrize("rounds", [1, 2, 12])
def test_the_weights_are_finite_non_negative_one_per_trajectory(mode, rounds):
    history, inference, rl = weights(mode, fed(mode, rounds))
    for window in (inference, rl):
        if window is not None:  # None (the RL window only): every stored transition alike
            window = np.asarray(window, dtype=float)
            assert window.shape == history.round.shape
            assert np.isfinite(window).all() and (window >= 0).all()


@pytest.mark.parametrize("rounds", [1, 2, 12])
def test_the_inference_window_keeps_inference_data_only_and_some_of_it(mode, rounds):
    history, inference, _ = weights(mode, fed(mode, rounds))
    inference = np.asarray(inference, dtype=float)
    assert inference[~history.for_inference].sum() == 0, "RL-only episodes are not inference data"
    assert inference.sum() > 0, "the window keeps no trajectory: the inference network would have nothing"


@pytest.mark.parametrize("rounds", [1, 2, 12])
def test_the_rl_batch_keeps_the_latest_round(mode, rounds):
    history, _, rl = weights(mode, fed(mode, rounds))
    if rl is not None:
        assert np.asarray(rl, dtype=float)[history.round == history.current_round].sum() > 0


def test_the_same_seed_draws_the_same_batches_also_after_a_checkpoint(mode):
    buf = fed(mode, 12)
    restored = buffers.MultiTaskBuffer(2, memory=mode)
    restored.load_state_dict(buf.state_dict())
    restored.set_clock(*buf.clock)
    for draw in ("sample_context", "sample_transitions", "sample_trajectories"):
        first, again, resumed = (getattr(b, draw)(0, 32, np.random.default_rng(5)) for b in (buf, buf, restored))
        for key in first:
            np.testing.assert_array_equal(first[key], again[key])
            np.testing.assert_array_equal(first[key], resumed[key])


def test_its_ages_are_finite(mode):
    ages = fed(mode, 12).mean_ages()
    assert all(np.isfinite(age) and 0 <= age <= 12 * 16 for age in ages.values()), ages


def test_pearl_trains_with_it(mode, tmp_path):
    """Two tiny iterations of pearl.py with --memory MODE: the run finishes and logs its data's age."""
    tiny = ["--rl-updates-per-iter", "3", "--tasks-per-iter", "2", "--meta-batch", "2", "--batch-size", "8",
            "--context-size", "8", "--hidden", "16", "--encoder-hidden", "16", "--initial-episodes", "1"]
    run_dir = pearl.main(tiny + ["--memory", mode, "--iterations", "2", "--final-runs", "1", "--out", str(tmp_path)])
    header, *rows = (run_dir / "progress.csv").read_text().splitlines()
    assert len(rows) == 2 and {"inference_age", "rl_age"} <= set(header.split(","))
