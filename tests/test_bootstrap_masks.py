"""``agent.bootstrap_masks=position`` in training: the authors' Keras bootstrap memory, the same run as the
default until the replay memory is full, another after; a seed in a population is still the seed alone."""

import csv

import torch

from rpf_torchrl.config import compose
from rpf_torchrl.train import train

from .tiny_runs import TRAIN

TINY = TRAIN + ["training.replay_capacity=450"]


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in csv.DictReader(f)]


def test_position_masks_change_learning_only_once_the_memory_is_full(tmp_path):
    # one transition per step: the 450 slots fill at ~450 steps (plus the dropped time-outs)
    train(compose(TINY + ["seed=2"]), run_dir=tmp_path / "transition")
    train(compose(TINY + ["seed=2", "agent.bootstrap_masks=position"]), run_dir=tmp_path / "position")
    a, b = (_rows(tmp_path / x / "metrics.csv") for x in ("transition", "position"))
    assert [r["step"] for r in a] == [r["step"] for r in b] == ["0", "200", "400", "600"]
    assert a[:2] == b[:2]  # steps 0 and 200: the memory is not full yet, the same run bit for bit
    assert a[3] != b[3]
    pop = tmp_path / "pop"
    train(compose(TINY + ["training.seeds=[5,2]", "agent.bootstrap_masks=position"]), run_dir=pop)
    assert (pop / "rpf_seed2" / "metrics.csv").read_bytes() == (tmp_path / "position" / "metrics.csv").read_bytes()
    x = torch.load(pop / "rpf_seed2" / "agent.pt", weights_only=False)["net"]
    y = torch.load(tmp_path / "position" / "agent.pt", weights_only=False)["net"]
    assert all(torch.equal(x[k], y[k]) for k in x)
