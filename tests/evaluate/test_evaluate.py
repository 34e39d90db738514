"""Empirical evaluation: the paper's protocol on the true camera, files a person can read."""

from __future__ import annotations

import csv

import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.evaluate import run
from spvt_rl.models.checkpoint import save_checkpoint
from spvt_rl.models.controller import MLPController
from spvt_rl.reports.evaluation import write_evaluation
from spvt_rl.tasks import make_task
from spvt_rl.tasks.rollout import evaluate_controllers


class ConstantSteer(torch.nn.Module):
    """Always the same controller output: a poor controller to contrast with."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, image):
        return torch.full((image.shape[0], 1), self.value)


@pytest.fixture(scope="module")
def lane():
    return make_task(compose(["task=lane"]).task)


def _controller(task, seed):
    torch.manual_seed(seed)
    return MLPController(task.image_shape, task.action_dim, hidden=(16,)).eval()


def test_returns_in_range_and_same_initial_states(lane):
    controllers = {"a": _controller(lane, 0), "hard_left": ConstantSteer(1.0)}
    results = evaluate_controllers(lane, controllers, episodes=6, steps=30, seed=3, progress=False)
    starts = [r.states[:, 0] for r in results.values()]
    assert torch.equal(starts[0], starts[1])
    for r in results.values():
        assert ((r.returns >= 0) & (r.returns <= 30)).all()
        assert (r.lengths <= 30).all()
    # steering hard one way leaves the lane: every episode ends in a violation, early
    hard = results["hard_left"]
    assert hard.violated.all()
    assert (hard.lengths < 30).all()
    # a violation ends the episode: no state is recorded after it
    i = 0
    end = int(hard.lengths[i])
    assert torch.isnan(hard.states[i, end + 1 :]).all()
    assert not lane.is_safe(hard.states[i, end : end + 1]).item()


def test_same_seed_reproduces_returns(lane):
    c = {"a": _controller(lane, 1)}
    r1 = evaluate_controllers(lane, c, episodes=3, steps=15, seed=5, progress=False)["a"]
    r2 = evaluate_controllers(lane, c, episodes=3, steps=15, seed=5, progress=False)["a"]
    assert torch.equal(r1.returns, r2.returns)


def test_written_files(lane, tmp_path):
    controllers = {"a": _controller(lane, 0), "b": _controller(lane, 2)}
    results = evaluate_controllers(lane, controllers, episodes=5, steps=20, seed=1, progress=False)
    meta = {"task": "lane", "episodes": 5, "steps": 20, "seed": 1, "obs": "camera", "seconds": 1}
    summary = write_evaluation(tmp_path, lane, results, meta, examples=2)
    with (tmp_path / "eval_returns.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 5 and set(rows[0]) == {"episode", "a", "b"}
    assert float(rows[0]["a"]) == pytest.approx(float(results["a"].returns[0]), abs=1e-3)
    assert summary["b"]["violations"] == int(results["b"].violated.sum())
    for png in ("eval_returns.png", "eval_trajectories.png"):
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert "| a |" in (tmp_path / "eval_summary.md").read_text()


def test_command_with_checkpoints(lane, tmp_path, spvt_home):
    paths = []
    for i in range(2):
        path = tmp_path / f"c{i}.pt"
        ctrl = _controller(lane, i)
        arch = {
            "kind": "mlp_controller",
            "image_shape": list(lane.image_shape),
            "action_dim": 1,
            "hidden": [16],
        }
        save_checkpoint(path, ctrl, arch)
        paths.append(f"c{i}:{path}")
    cfg = compose(["task=lane", "preset=smoke", f"controllers=[{paths[0]},{paths[1]}]"])
    out = tmp_path / "run"
    summary = run(cfg, out)
    assert set(summary) == {"c0", "c1"}
    with (out / "eval_returns.csv").open() as fh:
        assert next(csv.reader(fh)) == ["episode", "c0", "c1"]


def test_task_without_camera_needs_generator_obs():
    from spvt_rl.tasks.base import Task

    class NoCamera(Task):  # minimal stand-in: only what the check looks at
        name = "nocam"

        def __init__(self):
            pass

        sample_initial_states = condition = condition_bounds = None
        output_to_action = action_to_output = is_safe = box_is_safe = None
        safety_score = safety_score_bounds = reward = None

    with pytest.raises(ValueError, match="no true camera"):
        evaluate_controllers(NoCamera(), {"a": ConstantSteer(0.0)}, episodes=1, steps=1)
