"""Agent snapshots during training (training.snapshot_steps) and their evaluation and summary as milestones."""

import csv
import json
import shutil

import pytest
import torch
from hydra.errors import ConfigCompositionException

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.evaluation import read_agent_file
from rpf_torchrl.reproduce import evaluate_runs, find_milestones, summarize_milestones
from rpf_torchrl.train import train

TINY = ["training=debug", "training.total_steps=300", "evaluation.interval=150", "evaluation.num_episodes=4",
        "evaluation.ood_speeds=[20]", "logger.progress_bar=false"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("snap")
    train(compose(TINY + ["training.snapshot_steps=[150,300]"]), run_dir=root / "sweep" / "rpf_seed0")
    train(compose(TINY), run_dir=root / "plain" / "rpf_seed0")  # the same run without snapshots
    train(compose(TINY + ["training.total_steps=150"]), run_dir=root / "short" / "rpf_seed0")  # ends at 150
    return root


def test_the_last_snapshot_is_byte_identical_to_agent_pt(runs):
    run = runs / "sweep" / "rpf_seed0"
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["150", "300"]
    assert (run / "snapshots" / "300" / "agent.pt").read_bytes() == (run / "agent.pt").read_bytes()
    assert (run / "snapshots" / "150" / "agent.pt").read_bytes() != (run / "agent.pt").read_bytes()


def test_a_snapshot_holds_the_networks_of_its_step(runs):
    snap = read_agent_file(runs / "sweep" / "rpf_seed0" / "snapshots" / "150" / "agent.pt")
    short = read_agent_file(runs / "short" / "rpf_seed0" / "agent.pt")  # a run that ended at step 150
    assert snap["step"] == short["step"] == 150
    assert snap["net"].keys() == short["net"].keys()
    assert all(torch.equal(snap["net"][k], short["net"][k]) for k in snap["net"])


def test_snapshots_change_no_number(runs):
    a = (runs / "sweep" / "rpf_seed0" / "metrics.csv").read_bytes()
    assert a == (runs / "plain" / "rpf_seed0" / "metrics.csv").read_bytes()


@pytest.mark.parametrize("steps, match", [
    ("[0]", r"training.snapshot_steps=\[0\] is outside sorted, distinct steps in \[1, training.total_steps=300\]"),
    ("[300,150]", "training.snapshot_steps=.300, 150. is outside sorted"),
    ("[150,150]", "training.snapshot_steps=.150, 150. is outside sorted"),
    ("[350]", "training.snapshot_steps=.350. is outside"),
    ("[160]", "training.snapshot_steps=.160.: 160 is not a multiple of training.num_envs"),
])
def test_snapshot_steps_are_checked(steps, match):
    with pytest.raises(ValueError, match=match):
        to_config(compose(TINY + [f"training.snapshot_steps={steps}"]))


def test_snapshot_steps_must_be_integers_at_compose_time():
    with pytest.raises(ConfigCompositionException, match="training.snapshot_steps"):
        compose(TINY + ["training.snapshot_steps=[abc]"])


def test_snapshot_steps_may_change_on_resume_and_a_population_snapshots_every_seed(tmp_path):
    pop = TINY + ["training.seeds=[0,1]"]
    train(compose(pop + ["training.stop_after_steps=150"]), run_dir=tmp_path / "rpf_seeds0-1")
    assert not any(tmp_path.rglob("snapshots"))
    train(compose(pop + ["training.snapshot_steps=[300]"]), run_dir=tmp_path / "rpf_seeds0-1")  # resumes at 150
    for seed in (0, 1):
        run = tmp_path / "rpf_seeds0-1" / f"rpf_seed{seed}"
        assert (run / "snapshots" / "300" / "agent.pt").read_bytes() == (run / "agent.pt").read_bytes()
        assert read_agent_file(run / "agent.pt")["config"]["seed"] == seed


def test_milestones_are_evaluated_and_summarised(runs, tmp_path):
    sweep = runs / "sweep"
    assert {s: sorted(a) for s, a in find_milestones(sweep).items()} == {150: ["rpf"], 300: ["rpf"]}
    written = evaluate_runs(sweep)
    snap = sweep / "rpf_seed0" / "snapshots"
    assert set(written) == {sweep / "rpf_seed0" / "evaluation.json", snap / "150" / "evaluation.json",
                            snap / "300" / "evaluation.json"}
    assert json.loads((snap / "150" / "evaluation.json").read_text())["step"] == 150
    # the last milestone is the final agent: the same evaluation, byte for byte
    assert (snap / "300" / "evaluation.json").read_bytes() == (sweep / "rpf_seed0" / "evaluation.json").read_bytes()
    assert evaluate_runs(sweep) == []  # all evaluated at their steps: nothing to redo

    out = summarize_milestones(sweep, tmp_path)
    assert sorted(out) == [150, 300] and out[150]["scale"]["steps"] == 150
    m = tmp_path / "milestones" / "150"
    assert json.loads((m / "summary.json").read_text())["scale"]["steps"] == 150
    with open(m / "metrics_rpf_seed0.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 150]  # the curve up to the milestone only
    assert not (m / "agents").exists()
    ev150 = json.loads((snap / "150" / "evaluation.json").read_text())
    with open(m / "per_seed.csv") as f:
        row = next(r for r in csv.DictReader(f) if r["variant"] == "rpf")
    assert float(row["success_rate"]) == ev150["in_distribution"]["greedy"]["success_rate"]


def test_an_absent_or_unevaluated_milestone_is_named(runs, tmp_path):
    with pytest.raises(ValueError, match="no snapshots/450/agent.pt under"):
        evaluate_runs(runs / "sweep", milestone=450)
    with pytest.raises(ValueError, match="no snapshots/150/agent.pt under"):
        summarize_milestones(runs / "plain", tmp_path, milestone=150)


def _reproduce_main():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("reproduce_script", Path(__file__).resolve().parents[1] / "scripts" / "reproduce.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_the_cli_evaluates_and_summarises_one_milestone(runs, tmp_path, capsys):
    main = _reproduce_main()
    sweep = str(runs / "sweep")
    main(["evaluate", "--sweep-dir", sweep, "--milestone", "150"])
    main(["summarize", "--sweep-dir", sweep, "--out", str(tmp_path), "--milestone", "150"])
    assert f"wrote {tmp_path}/milestones/150/summary.json" in capsys.readouterr().out
    assert not (tmp_path / "summary.json").exists()  # --milestone: that milestone only, not the final results
    assert sorted(p.name for p in (tmp_path / "milestones").iterdir()) == ["150"]
    with pytest.raises(SystemExit) as e:
        main(["summarize", "--sweep-dir", sweep, "--out", str(tmp_path), "--milestone", "450"])
    assert str(e.value).startswith("error: no snapshots/450/agent.pt under") and "\n" not in str(e.value)


def test_the_cli_leaves_the_milestones_out_with_final_only(runs, tmp_path, capsys):
    main = _reproduce_main()
    sweep = tmp_path / "sweep"
    shutil.copytree(runs / "sweep", sweep, ignore=shutil.ignore_patterns("evaluation.*"))
    main(["evaluate", "--sweep-dir", str(sweep), "--final-only"])
    assert (sweep / "rpf_seed0" / "evaluation.json").exists()
    assert not list((sweep / "rpf_seed0" / "snapshots").rglob("evaluation.json"))  # no snapshot evaluated
    main(["evaluate", "--sweep-dir", str(sweep)])  # without it: the snapshots too
    assert len(list((sweep / "rpf_seed0" / "snapshots").rglob("evaluation.json"))) == 2
    out = tmp_path / "out"
    main(["summarize", "--sweep-dir", str(sweep), "--out", str(out), "--final-only"])
    assert (out / "summary.json").exists() and not (out / "milestones").exists()
    assert "milestones/" not in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["summarize", "--sweep-dir", str(sweep), "--out", str(out), "--final-only", "--milestone", "150"])
    assert "--final-only (the final agents) and --milestone (one step's snapshots) exclude each other" in capsys.readouterr().err
