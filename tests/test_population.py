"""Population training (``training.seeds``): S agents in lockstep in one process are a pure speed-up —
each seed's run folder, metrics and networks are bit for bit those of the seed trained alone."""

import csv

import pytest
import torch

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import Trainer, own_member, train

from .tiny_runs import TRAIN

TINY = TRAIN


def _bytes(path):
    return path.read_bytes()


def _net(run):
    return torch.load(run / "agent.pt", weights_only=False)["net"]


@pytest.mark.parametrize("agent", ["rpf", "dqn", "rpf-ensemble_target"])
def test_each_seed_of_a_population_is_bitwise_the_seed_trained_alone(agent, tmp_path):
    # rpf-ensemble_target: each seed's target averages its own members only (agent.target_action=ensemble)
    agent, *option = agent.split("-")
    base = TINY + [f"agent={agent}"] + (["agent.target_action=ensemble"] if option else [])
    # 4 seeds x 2 environments: the simulator steps 8 rows together, enough for torch's vectorised kernels
    # (a batch-size-dependent torch.pow in the IDM made seeds differ in the last bit here, issue 14 session)
    finals = train(compose(base + ["training.seeds=[3,1,4,0]"]), run_dir=tmp_path / "pop")
    assert [f["seed"] for f in finals] == [3, 1, 4, 0] and all(f["steps"] == 600 for f in finals)
    for seed in (1, 4):  # agents 1 and 2 of the population (agent 0's members start where they do alone)
        alone = tmp_path / f"alone{seed}"
        train(compose(base + [f"seed={seed}"]), run_dir=alone)
        member = tmp_path / "pop" / f"{agent}_seed{seed}"
        assert _bytes(member / "metrics.csv") == _bytes(alone / "metrics.csv")
        a, b = _net(member), _net(alone)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
        # the seed's agent.pt and checkpoint are a single run's: config of seed `seed`, no population
        cfg = torch.load(member / "agent.pt", weights_only=False)["config"]
        assert cfg["seed"] == seed and cfg["training"]["seeds"] is None
        assert (member / "checkpoint" / "LATEST").exists() and (member / "train_log.csv").exists()
    # the seeds' runs differ from each other (independent agents, not copies)
    assert _bytes(tmp_path / "pop" / f"{agent}_seed1" / "metrics.csv") != _bytes(
        tmp_path / "pop" / f"{agent}_seed4" / "metrics.csv")


def test_a_killed_population_resumes_exactly(tmp_path):
    base = TINY + ["agent=rpf", "training.seeds=[0,2]"]
    train(compose(base), run_dir=tmp_path / "full")
    part = train(compose(base + ["training.stop_after_steps=500"]), run_dir=tmp_path / "resumed")
    assert all(p["steps"] == 500 for p in part)
    train(compose(base), run_dir=tmp_path / "resumed")
    for seed in (0, 2):
        name = f"rpf_seed{seed}"
        assert _bytes(tmp_path / "full" / name / "metrics.csv") == _bytes(tmp_path / "resumed" / name / "metrics.csv")


def test_a_seed_of_a_population_resumes_alone(tmp_path):
    # each seed's checkpoint is a single run's: seed 2, killed inside a population, finishes alone
    base = TINY + ["agent=dqn"]
    train(compose(base + ["training.seeds=[0,2]", "training.stop_after_steps=500"]), run_dir=tmp_path / "pop")
    train(compose(base + ["seed=2"]), run_dir=tmp_path / "pop" / "dqn_seed2")
    train(compose(base + ["seed=2"]), run_dir=tmp_path / "alone")
    assert _bytes(tmp_path / "pop" / "dqn_seed2" / "metrics.csv") == _bytes(tmp_path / "alone" / "metrics.csv")


def test_a_killed_population_resumes_regrouped(tmp_path):
    # a population can be split (or merged) at a checkpoint, e.g. onto two cores: seeds [0,1,2] killed at
    # 400 steps and finished as the populations [2,0] and [1] end bit for bit as the uninterrupted run;
    # [1] runs in a population folder of its own, its seed folder moved there (two processes cannot share
    # a population folder: each locks it), [2,0] in the old one
    import shutil

    base = TINY + ["agent=rpf"]
    train(compose(base + ["training.seeds=[0,1,2]"]), run_dir=tmp_path / "full")
    train(compose(base + ["training.seeds=[0,1,2]", "training.stop_after_steps=400"]), run_dir=tmp_path / "split")
    (tmp_path / "other").mkdir()
    shutil.move(tmp_path / "split" / "rpf_seed1", tmp_path / "other" / "rpf_seed1")
    train(compose(base + ["training.seeds=[2,0]"]), run_dir=tmp_path / "split")
    train(compose(base + ["training.seeds=[1]"]), run_dir=tmp_path / "other")
    for seed, folder in ((0, "split"), (1, "other"), (2, "split")):
        name = f"rpf_seed{seed}"
        assert _bytes(tmp_path / "full" / name / "metrics.csv") == _bytes(tmp_path / folder / name / "metrics.csv")
        a, b = _net(tmp_path / "full" / name), _net(tmp_path / folder / name)
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_population_refuses_a_partial_set_of_checkpoints(tmp_path):
    # seed 0 is past its first checkpoint (two versions): seed 1's missing one is not an interrupted first
    # save, and starting again from step 0 would lose seed 0's work: refused, naming the folder
    base = TINY + ["training.seeds=[0,1]", "training.stop_after_steps=400"]
    train(compose(base), run_dir=tmp_path)
    import shutil

    shutil.rmtree(tmp_path / "rpf_seed1" / "checkpoint")
    with pytest.raises(ValueError, match="no checkpoint in .*rpf_seed1"):
        train(compose(base), run_dir=tmp_path)


@pytest.mark.parametrize("target_action", ["member", "ensemble"])
def test_no_update_runs_the_prior_network(target_action, tmp_path, monkeypatch):
    # the prior's values come from the replay memory (stored at insertion): no trunk call of the loss
    # ever gets the prior's weights (with the ensemble's target action, its mean prior at s' too)
    from rpf_torchrl.modules.ensemble import _EnsembleTrunk

    cfg = to_config(compose(TINY + ["training.total_steps=200", f"agent.target_action={target_action}"]))
    trainer = Trainer(cfg, tmp_path)
    prior_ids = {id(w) for w in trainer.loss._fast_weights()[3]}
    real, calls = _EnsembleTrunk.functional, []

    def spy(self, weights, obs):
        calls.append(id(weights[0]) in prior_ids)
        return real(self, weights, obs)

    monkeypatch.setattr(_EnsembleTrunk, "functional", spy)
    trainer.run()
    assert trainer.updates > 0 and calls and not any(calls)
    batch = trainer._sample()
    K, M, A = cfg.agent.num_members, cfg.agent.batch_size, 6
    assert batch["prior_value"].shape == (K, M, A) and batch["next", "prior_value"].shape == (K, M, A)
    # the stored value is the row's own member's prior at the sampled state
    p = trainer.net.prior_values(batch["observation"].reshape(-1, 27)).view(K, M, K, A)
    torch.testing.assert_close(batch["prior_value"], own_member(p, K), rtol=0, atol=1e-6)
    stored_keys = ["prior_value", ("next", "prior_value")]
    if target_action == "ensemble":  # the mean of the members' priors at the row's s'
        p_next = trainer.net.prior_values(batch["next", "observation"].reshape(-1, 27)).view(K, M, K, A)
        torch.testing.assert_close(batch["next", "ensemble_prior_value"], p_next.mean(2), rtol=0, atol=1e-6)
        stored_keys.append(("next", "ensemble_prior_value"))
    else:
        assert ("next", "ensemble_prior_value") not in batch.keys(True)
    monkeypatch.undo()
    # and the loss computes the same as with the prior network run in the update
    with torch.no_grad():
        stored = trainer.loss(batch)["loss"]
        rerun = trainer.loss(batch.exclude(*stored_keys))["loss"]
    torch.testing.assert_close(stored, rerun, rtol=1e-5, atol=1e-6)


def test_own_member_keeps_each_rows_member():
    v = torch.arange(4 * 3 * 2 * 1, dtype=torch.float32).view(4, 3, 2, 1)  # S K = 4 rows, K = 2
    out = own_member(v, 2)
    assert out.shape == (4, 3, 1)
    assert torch.equal(out[0], v[0, :, 0]) and torch.equal(out[1], v[1, :, 1])
    assert torch.equal(out[2], v[2, :, 0]) and torch.equal(out[3], v[3, :, 1])


def test_population_run_folder_names():
    from pathlib import Path

    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rpf_torchrl.config import run_name

    assert run_name("rpf", 0, [0, 1, 2]) == "rpf_seeds0-1-2" and run_name("dqn", 7) == "dqn_seed7"
    GlobalHydra.instance().clear()
    conf = str(Path(__file__).resolve().parent.parent / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        pop = hydra_compose("config", ["training.seeds=[0,1,2]", "agent=dqn"], return_hydra_config=True)
        one = hydra_compose("config", ["seed=4"], return_hydra_config=True)
    GlobalHydra.instance().clear()
    assert pop.hydra.run.dir == "outputs/default/dqn_seeds0-1-2" and pop.hydra.sweep.subdir == "dqn_seeds0-1-2"
    assert one.hydra.run.dir == "outputs/default/rpf_seed4"


@pytest.mark.parametrize("seeds", ["[]", "[1,1]", "[-1]"])
def test_invalid_population_seeds_are_refused(seeds):
    with pytest.raises(ValueError, match="training.seeds"):
        to_config(compose([f"training.seeds={seeds}"]))


def test_population_seed_equal_to_the_test_set_seed_is_refused():
    with pytest.raises(ValueError, match="evaluation.seed"):
        to_config(compose(["training.seeds=[0,20200920]"]))


def test_a_population_killed_between_its_seeds_saves_resumes_from_the_common_step(tmp_path):
    # the seeds' checkpoints are written one after the other: a kill in between leaves seed 0 one version
    # ahead; the resume takes every seed from the step they all have (each store keeps its previous version)
    import shutil

    from rpf_torchrl.checkpoint import CheckpointStore

    base = TINY + ["agent=dqn", "training.seeds=[0,1]"]
    train(compose(base), run_dir=tmp_path / "full")
    train(compose(base + ["training.stop_after_steps=450"]), run_dir=tmp_path / "killed")
    store = CheckpointStore(tmp_path / "killed" / "dqn_seed1" / "checkpoint")
    assert [CheckpointStore.step_of(v) for v in store.versions()] == [400, 200]
    shutil.rmtree(store.versions()[0])  # seed 1's save at 400 never happened
    (store.root / "LATEST").write_text(store.versions()[0].name + "\n")
    with pytest.warns(RuntimeWarning, match="resuming every seed from step 200"):
        train(compose(base), run_dir=tmp_path / "killed")
    for seed in (0, 1):
        name = f"dqn_seed{seed}"
        assert _bytes(tmp_path / "full" / name / "metrics.csv") == _bytes(tmp_path / "killed" / name / "metrics.csv")
