"""Per-backup inflation of the Double DQN target on a checkpoint's own replay memory.
For transitions i whose successor i+1 is stored (one env: slot i+1 is the next step unless the episode ended),
member k's target at s' = s_{i+1} evaluates k's own best action a_k* = argmax_a Q_k(s', a) (online) with the target
network; the action the behaviour policy then took at s' is a_{i+1}. inflation_k = Qbar_k(s', a_k*) - Qbar_k(s', a_{i+1}).
Averaged over the transitions in member k's bootstrap subset. Usage: backup_inflation.py <seed run folder> [n]"""
import sys
from pathlib import Path
import torch
from tensordict import TensorDict
from rpf_torchrl.checkpoint import load_state
from rpf_torchrl.evaluation import load_agent

torch.set_num_threads(1)
run = Path(sys.argv[1]); n = int(sys.argv[2]) if len(sys.argv) > 2 else 20000
ck = run / "checkpoint" / (run / "checkpoint" / "LATEST").read_text().strip()
net, cfg = load_agent(run / "agent.pt")
state = load_state(ck)
net.load_state_dict(state["net"])
tgt, _ = load_agent(run / "agent.pt")
pre = "target_value_network_params.module.net."
tsd = {k[len(pre):]: v for k, v in state["loss"].items() if k.startswith(pre)}
sd = dict(state["net"]); sd.update(tsd); tgt.load_state_dict(sd)
rb = TensorDict.load_memmap(ck / "replay" / "storage")
N = rb.shape[0]
g = torch.Generator().manual_seed(0)
i = torch.randint(0, N - 1, (n,), generator=g)
done = rb["next", "done"][i].view(-1)
succ = torch.isclose(rb["observation"][i + 1], rb["next", "observation"][i]).all(-1) & ~done
i = i[succ]
s1 = rb["observation"][i + 1]; a1 = rb["action"][i + 1]; m1 = rb["action_mask"][i + 1][:, :6]
assert torch.equal(m1, rb["next", "action_mask"][i][:, :6])
K = net.num_members
bits = rb["bootstrap_bits"][i].to(torch.int32)
with torch.no_grad():
    q = net(s1)  # [n, K, A]
    qt = tgt(s1)
allowed = m1.unsqueeze(1).expand_as(q)
a_star = q.masked_fill(~allowed, -torch.inf).argmax(-1)  # [n, K]
y = qt.gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
yb = qt.gather(-1, a1.view(-1, 1, 1).expand(-1, K, 1)).squeeze(-1)
mem = torch.stack([(bits >> k) & 1 for k in range(K)], 1).bool() if K > 1 else torch.ones(len(i), 1, dtype=torch.bool)
infl = (y - yb)[mem]; dis = (a_star != a1.view(-1, 1))[mem].float()
per_k = [((y - yb)[:, k][mem[:, k]]).mean().item() for k in range(K)]
print(f"{run} @ {ck.name}: {len(i)} transitions with a stored successor; member-transitions {int(mem.sum())}")
print(f"  own best action at s' != the action taken there: {dis.mean():.3f}; inflation Qbar(s',a*) - Qbar(s',a_taken): "
      f"mean {infl.mean():+.4f} (per member {min(per_k):+.4f}..{max(per_k):+.4f}); where they differ {infl[dis.bool()].mean():+.4f}")
