"""Imports run one way (DESIGN.md): evaluation and the network factory never pull in the trainer."""

import subprocess
import sys

import pytest


def _modules_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print('\\n'.join(m for m in sys.modules if m.startswith('rpf_torchrl')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


@pytest.mark.parametrize("module", ["rpf_torchrl.evaluation", "rpf_torchrl.factory", "rpf_torchrl.analysis"])
def test_module_does_not_import_the_trainer(module):
    loaded = _modules_after_import(module)
    assert module in loaded  # the probe itself works
    assert "rpf_torchrl.train" not in loaded


def test_evaluation_loads_an_agent_without_the_trainer(tmp_path):
    """load_agent builds its network with the factory: loading a file never imports rpf_torchrl.train."""
    code = (
        "import sys, torch\n"
        "from dataclasses import asdict\n"
        "from rpf_torchrl.config import Config\n"
        "from rpf_torchrl.factory import make_network\n"
        "from rpf_torchrl.evaluation import load_agent\n"
        "cfg = Config()\n"
        f"path = {str(tmp_path / 'agent.pt')!r}\n"
        "torch.save({'net': make_network(cfg.agent, seed=0).state_dict(), 'config': asdict(cfg), 'step': 7}, path)\n"
        "net, loaded = load_agent(path)\n"
        "assert loaded.agent.num_members == cfg.agent.num_members\n"
        "print('rpf_torchrl.train' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_train_reexports_the_factory():
    from rpf_torchrl import factory, train

    assert train.make_network is factory.make_network
    assert train.SEED_OFFSETS is factory.SEED_OFFSETS
