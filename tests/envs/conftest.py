import pytest
import torch


def _random_legal(mask: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Uniformly random legal learned action per row of ``mask`` ``[*B, 7]`` (its first 6 columns)."""
    mask = mask[..., :6]
    scores = torch.rand(mask.shape, generator=g)
    scores = torch.where(mask, scores, torch.full_like(scores, -1.0))
    return scores.argmax(-1)


def _set_state(env, row: int = 0, **cols):
    """Overwrite the dynamic state of one row, e.g. ``pos=[5 values]`` (column 0 = ego)."""
    for name, values in cols.items():
        key = {"pos": "pos_BV", "vel": "vel_BV", "acc": "acc_BV", "wait": "wait_BV"}[name]
        buf = env._buffers[key].clone()
        buf[row] = torch.as_tensor(values, dtype=buf.dtype)
        env._buffers[key] = buf


@pytest.fixture
def random_legal():
    return _random_legal


@pytest.fixture
def set_state():
    return _set_state


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)
