"""``training.timeouts``: what the replay memory keeps of a timed-out episode's end — "drop" (paper III-G),
"bootstrap" (the last transition kept, not terminal), "keras_rl" (kept, plus the authors' keras-rl link
from the time-out state to the next episode's first state, reward 0, not terminal) and "terminal" (kept as
terminal)."""

import pytest
import torch
from omegaconf.errors import ValidationError

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import Trainer, train

from .tiny_runs import TRAIN

TINY = TRAIN + ["env.max_time=3.0"]  # time-outs every few decisions


def test_an_unknown_timeouts_mode_is_refused_naming_the_key():
    with pytest.raises((ValueError, ValidationError), match="training.timeouts"):
        to_config(compose(TINY + ["training.timeouts=keep"]))


def _stored(trainer, i=0):
    """Seed ``i``'s stored transitions in insertion order (the memory has not wrapped)."""
    rb = trainer.replay
    n = rb.lengths[i]
    assert rb.write_counts[i] == n  # not wrapped: slot order is insertion order
    return {k: rb._leaves[k][i * rb.capacity : i * rb.capacity + n] for k in rb._leaves}


def _collect_and_store(mode, agent, steps=8):
    cfg = to_config(compose(TINY + [f"agent={agent}", f"training.timeouts={mode}", "training.seeds=[0,1]"]))
    import tempfile

    tmp = tempfile.mkdtemp()
    trainer = Trainer(cfg, tmp)
    collected = []
    for _ in range(steps):
        data = trainer._collect()
        collected.append((data.clone(), trainer.carrier.clone()))
        trainer._store(data)
        assert (data == collected[-1][0]).all()  # storing leaves the collected batch as it was
    return trainer, collected


@pytest.mark.parametrize("agent", ["rpf", "dqn"])
@pytest.mark.parametrize("mode", ["drop", "bootstrap", "keras_rl", "terminal"])
def test_each_mode_stores_what_it_says(mode, agent):
    trainer, collected = _collect_and_store(mode, agent)
    S, n, T = 2, 2, 25
    for i in range(S):  # seed i's rows [i n, (i+1) n)
        rows = [d[i * n : (i + 1) * n].reshape(-1) for d, _ in collected]  # per batch [n T], env row major
        timeouts = sum(int((r["next", "truncated"] & ~r["next", "terminated"]).sum()) for r in rows)
        steps = sum(r.numel() for r in rows)
        assert timeouts >= 5, "the test needs time-outs (env.max_time=3)"
        stored = _stored(trainer, i)
        tout = stored[("next", "truncated")].squeeze(-1) & ~stored[("next", "terminated")].squeeze(-1)
        if mode == "drop":
            assert trainer.replay.lengths[i] == steps - timeouts and not bool(tout.any())
            continue
        if mode == "terminal":  # every time-out's last transition is kept, as terminal; nothing else changes
            assert trainer.replay.lengths[i] == steps and not bool(tout.any())
            trunc = stored[("next", "truncated")].squeeze(-1)
            assert int(trunc.sum()) == timeouts and bool(stored[("next", "terminated")].squeeze(-1)[trunc].all())
            assert bool(stored[("next", "done")].squeeze(-1)[trunc].all())
            flat = torch.cat(rows)
            assert torch.equal(stored[("next", "terminated")].squeeze(-1),
                               (flat["next", "terminated"] | flat["next", "truncated"]).squeeze(-1))
            assert torch.equal(stored["observation"], flat["observation"])
            continue
        assert int(tout.sum()) == timeouts  # every time-out's last transition is kept ...
        assert not bool(stored[("next", "terminated")][tout].any())  # ... as not terminal
        if mode == "bootstrap":
            assert trainer.replay.lengths[i] == steps
            continue
        assert trainer.replay.lengths[i] == steps + timeouts  # one link per time-out
        # per collector batch: its n T transitions, then one link per time-out in it, in the same order
        offset = 0
        for (d, carrier), r in zip(collected, rows):
            t_out = (r["next", "truncated"] & ~r["next", "terminated"]).view(-1)
            k = int(t_out.sum())
            real = {key: v[offset : offset + n * T] for key, v in stored.items()}
            link = {key: v[offset + n * T : offset + n * T + k] for key, v in stored.items()}
            offset += n * T + k
            assert torch.equal(real["observation"], r["observation"])  # the batch as collected
            if not k:
                continue
            # from the time-out state ...
            assert torch.equal(link["observation"], r["next", "observation"][t_out])
            assert torch.equal(link["action_mask"], r["next", "action_mask"][t_out])
            # ... with a legal action there, reward 0, not terminal ...
            assert bool(link["action_mask"].gather(-1, link["action"].view(-1, 1)).all())
            assert bool((link[("next", "reward")] == 0).all())
            for flag in ("done", "terminated", "truncated"):
                assert not bool(link[("next", flag)].any())
            # ... to the next episode's first state: the env row's following input (the next step of the batch,
            # or the carried state after it)
            d_i, c_i = d[i * n : (i + 1) * n], carrier[i * n : (i + 1) * n]
            follow = torch.cat([d_i["observation"][:, 1:], c_i["observation"][:, None]], 1).reshape(n * T, -1)
            assert torch.equal(link[("next", "observation")], follow[t_out])
            assert not torch.equal(link[("next", "observation")], link["observation"])
        assert offset == trainer.replay.lengths[i]


@pytest.mark.parametrize("agent,mode", [("rpf", "keras_rl"), ("dqn", "keras_rl"), ("rpf", "terminal")])
def test_a_seed_in_a_population_is_bitwise_the_seed_alone_and_the_mode_changes_learning(agent, mode, tmp_path):
    short = ["training.total_steps=300", "evaluation.interval=150"]
    base = TINY + short + [f"agent={agent}", f"training.timeouts={mode}"]
    train(compose(base + ["training.seeds=[3,1]"]), run_dir=tmp_path / "pop")
    train(compose(base + ["seed=1"]), run_dir=tmp_path / "alone")
    member = tmp_path / "pop" / f"{agent}_seed1"
    assert (member / "metrics.csv").read_bytes() == (tmp_path / "alone" / "metrics.csv").read_bytes()
    a = torch.load(member / "agent.pt", weights_only=False)["net"]
    b = torch.load(tmp_path / "alone" / "agent.pt", weights_only=False)["net"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and the mode changes the learning (the links are used), against the default drop
    train(compose(TINY + short + [f"agent={agent}", "seed=1"]), run_dir=tmp_path / "drop")
    c = torch.load(tmp_path / "drop" / "agent.pt", weights_only=False)["net"]
    assert not all(torch.equal(b[k], c[k]) for k in b)
