import pytest, torch
from tensordict import TensorDict
from rpf_torchrl.data import BootstrapReplayBuffer, PopulationReplayBuffer

def _td(n):
    return TensorDict({"observation": torch.rand(1, n, 27), ("next", "truncated"): torch.zeros(1, n, 1, dtype=torch.bool),
                       ("next", "terminated"): torch.zeros(1, n, 1, dtype=torch.bool)}, batch_size=[1, n])

def test_a_fill_sized_memory_is_named_when_a_buffer_of_another_capacity_loads_it(tmp_path):
    pop = PopulationReplayBuffer(seeds=[0], capacity=100, num_members=2, p_add=0.5, batch_size=4)
    pop.extend(_td(10))
    pop.dumps(0, tmp_path / "rb")
    with pytest.raises(ValueError, match=r"storage of 10 rows.*capacity 100.*BootstrapReplayBuffer\(capacity=10"):
        BootstrapReplayBuffer(capacity=100, num_members=2, seed=0).loads(tmp_path / "rb")
    rb = BootstrapReplayBuffer(capacity=10, num_members=2, seed=0)
    rb.loads(tmp_path / "rb")
    assert len(rb) == 10
