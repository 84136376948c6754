"""What test_pearl and test_varibad share: each env's sizes, the tiny runs' test sizes, and the env-specific
metrics that pearl.py and varibad.py both write."""
import math

import numpy as np

OBS_DIM = {"point": 2, "point-dense": 2, "cheetah": 17, "ant": 29}
HORIZON = {"point": 60, "point-dense": 60, "cheetah": 200, "ant": 200}
FINAL_RUNS = {"point": 2, "point-dense": 2, "cheetah": 1, "ant": 1}  # test runs per test task
EPISODES = {"point": 5, "point-dense": 5, "cheetah": 2, "ant": 2}  # per test run


def check_env_metrics(env, result, rows):
    """The cheetah's speed error and the ant's final distance: in adaptation.npz and in every periodic
    evaluation's columns for their env, absent for the others."""
    if env == "cheetah":  # success = band held; the speed error is its own array and its own columns
        assert (result["speed_error"].shape == result["success"].shape) and (result["speed_error"] >= 0).all()
        np.testing.assert_array_equal(result["success"], result["speed_error"] <= 0.5)
        last = result["speed_error"].shape[-1]  # the test runs' episodes
        assert all(math.isfinite(float(row[f"eval_speed_error_ep{last}"])) for row in rows)
    else:
        assert "speed_error" not in result.files and "eval_speed_error_ep1" not in rows[0]
    if env == "ant":  # the distance at the last step, in the npz and in the periodic evaluation's columns
        goals = result["tasks"][:, None, None, :]
        np.testing.assert_allclose(result["final_distance"],  # float32 positions: about 1e-7 off each
                                   np.linalg.norm(result["positions"][..., -1, :] - goals, axis=-1), atol=1e-6)
        last = result["final_distance"].shape[-1]
        assert all(math.isfinite(float(row[f"eval_final_distance_ep{last}"])) for row in rows)
    else:
        assert "final_distance" not in result.files and "eval_final_distance_ep1" not in rows[0]
