"""The paper's experiment end to end on the tiny preset: every method, both standard variants."""

import csv
import json

import pytest

from delip_pyro.cli.experiment import main
from delip_pyro.experiments.methods import ExperimentConfig, preset
from delip_pyro.experiments.summary import read_results


def test_tiny_sweep_runs_end_to_end_and_resumes(tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["--preset", "tiny", "--out", str(out), "--no-progress", "--exp-eval-episodes", "2"]
    assert main(args) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("cell ")]
    # one progress line per finished cell, counting down to the last
    assert len(lines) == 12 and lines[-1].startswith("cell 12/12 ") and "0 left, about 0 min to go" in lines[-1]
    assert all("return " in x for x in lines)
    for name in ("results.jsonl", "summary.csv", "model_quality.csv", "comparison.csv", "moved_goal.csv", "return_regret.png", "sweep.json"):
        assert (out / name).exists(), name
    records = read_results(out / "results.jsonl")
    # 2 variants x (delip, drqn at 2 sizes + oracle + random)
    assert len(records) == 12 and all(r["status"] == "ok" for r in records), [r.get("error") for r in records]
    for r in records:
        assert {"method", "episodes", "seed", "mean_return", "stderr_return", "mean_regret", "seconds_per_step",
                "simulations_per_step", "config", "version", "commit", "variant", "train_episodes", "train_seconds"} <= set(r)
        assert len(r["action_counts"]) == 3 and sum(r["action_counts"]) == 2 * 100  # 2 episodes of 100 steps
        # every DELIP model is diagnosed on held-out episodes of its own task
        if r["method"] == "delip":
            q = r["model_quality"]
            assert 0 <= q["doors_found"] <= 4 and q["states"] == "exact" and q["episodes"] == 20
            assert q["heldout_elbo_per_step"] <= q["heldout_iwae_per_step"] + 0.05
            assert q["elbo_gap_per_step"] == pytest.approx(q["heldout_log_likelihood_per_step"] - q["heldout_elbo_per_step"])
            # the goal's reward is kept as numbers, not only as found / not found
            assert q["goal_reward_found"] == (q["goal_reward_peak"] > 0.5 and q["open_reward_max_elsewhere"] < 0.5)
        else:
            assert "model_quality" not in r
    ro = [r for r in records if r["variant"] == "rewards-only" and r["method"] in ("delip", "drqn")]
    assert len(ro) == 4
    # the seed's reward-free pretraining was built once per method and shared by both sizes
    assert sorted(p.name for p in (out / "shared").iterdir()) == ["delip-pretrain-s0", "drqn-pretrain-s0"]
    assert json.loads((out / "sweep.json").read_text())["config"]["train_episodes"] == [10, 20]
    quality = list(csv.DictReader((out / "model_quality.csv").open()))
    assert sorted(r["cell_id"] for r in quality) == sorted(r["cell_id"] for r in records if r["method"] == "delip")
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert {r["model_ok_rate"] != "" for r in rows if r["method"] == "delip"} == {True}
    assert {r["model_ok_rate"] for r in rows if r["method"] != "delip"} == {""}
    # resuming recomputes nothing; a new sweep into the same folder is refused
    before = (out / "results.jsonl").read_text()
    assert main(args + ["--resume"]) == 0
    assert (out / "results.jsonl").read_text() == before
    capsys.readouterr()
    assert main(args) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    # a resume under other settings would mix two protocols; choosing fewer cells, or more workers, does not
    assert main(args + ["--resume", "--exp-simulations", "60"]) == 2
    err = capsys.readouterr().err
    assert "sweep.json" in err and "simulations: 50 there, 60 now" in err
    assert main(args + ["--resume", "--exp-workers", "2", "--exp-train-episodes", "10"]) == 0
    assert (out / "results.jsonl").read_text() == before


def test_status_says_what_a_sweep_has_left_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["--preset", "tiny", "--out", str(out), "--no-progress", "--exp-eval-episodes", "2", "--exp-methods", "oracle", "random"]) == 0
    assert main(["--status", str(out)]) == 0
    assert "4 of 4 cells finished, 0 left" in capsys.readouterr().out
    # an interrupted sweep: the last record lost
    results = out / "results.jsonl"
    records = results.read_text().splitlines()
    results.write_text("\n".join(records[:-1]) + "\n")
    lost = json.loads(records[-1])["cell_id"]
    assert main(["--status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 of 4 cells finished, 1 left" in text and f"left: {lost}" in text and "time left: about" in text
    assert len(results.read_text().splitlines()) == 3  # nothing ran
    # a sweep run one seed at a time is one sweep: the status counts every cell any run planned
    assert main(["--preset", "tiny", "--out", str(out), "--no-progress", "--exp-eval-episodes", "2", "--exp-methods", "oracle", "random",
                 "--seed", "1", "--exp-variants", "full-env", "--resume"]) == 0
    capsys.readouterr()
    assert main(["--status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "5 of 6 cells finished, 1 left" in text and f"left: {lost}" in text
    assert main(["--status", str(tmp_path / "nothing")]) == 2
    assert "no sweep.json" in capsys.readouterr().err


def test_presets_and_bad_settings():
    quick = preset("quick")
    assert quick.seeds == (0,) and max(quick.train_episodes) <= 8000
    # every variant, and the paper's reward-free pretraining
    assert set(quick.variants) == {"full-env", "rewards-only", "changed-reward"} and quick.pretrain_episodes == 8000
    assert ExperimentConfig().simulations == 2000 and ExperimentConfig().eval_episodes == 100
    # the paper's protocol, bounded by steps and updates only, so that no result depends on the load
    paper = preset("paper")
    assert paper.seeds == (0, 1, 2) and len(paper.train_episodes) >= 6
    assert min(paper.train_episodes) == 25 and max(paper.train_episodes) == 8000
    assert (paper.eval_episodes, paper.simulations, paper.rollout_depth, paper.particles, paper.pretrain_episodes) == (100, 2000, 30, 1000, 8000)
    assert set(paper.variants) == {"full-env", "rewards-only", "changed-reward"}
    assert set(paper.methods) == {"delip", "drqn", "oracle", "random"}
    assert paper.delip_max_steps > 0 and paper.delip_pretrain_max_steps > 0 and paper.drqn_max_epochs > 0
    assert paper.delip_time_budget_s == paper.delip_pretrain_time_budget_s == paper.drqn_time_limit_s == 0
    # the reward fit has its own budget; unset, it is the full fit's
    from delip_pyro.experiments.methods import _delip_train_config

    steps = {m: _delip_train_config(paper, m).max_steps for m in ("full", "pretrain", "rewards-only")}
    assert steps == {"full": 400, "pretrain": 432, "rewards-only": 800}
    assert _delip_train_config(preset("quick"), "rewards-only").max_steps == preset("quick").delip_max_steps
    with pytest.raises(ValueError, match="delip_reward_max_steps must be >= 0"):
        ExperimentConfig(delip_reward_max_steps=-1)
    with pytest.raises(ValueError, match="delip_reward_redraw_after must be >= 0"):
        ExperimentConfig(delip_reward_redraw_after=-1)
    # the sweep's reward fit is delip train's unless told otherwise
    from delip_pyro.inference.training import TrainConfig

    assert _delip_train_config(preset("paper"), "rewards-only").reward_redraw_after == TrainConfig().reward_redraw_after == 400
    # DELIP's model, guide and start settings, checked before any cell runs
    from delip_pyro.experiments.methods import delip_configs
    from delip_pyro.inference.model import ModelConfig

    model, guide, start = delip_configs(ExperimentConfig(delip_guide='{"rnn_hidden": 32, "emission": "model"}', delip_start='{"variances": "fit"}'))
    assert (guide.rnn_hidden, guide.emission, start.variances, start.method) == (32, "model", "fit", "grid-em")
    assert model.reward_min_log_var == ModelConfig().reward_min_log_var
    with pytest.raises(ValueError, match=r"delip_guide: \['rnn'\] are not GuideConfig settings it may set"):
        ExperimentConfig(delip_guide='{"rnn": 32}')
    with pytest.raises(ValueError, match="delip_model must be a JSON object of ModelConfig settings, got '\\[1\\]'"):
        ExperimentConfig(delip_model="[1]")
    with pytest.raises(ValueError, match="delip_model must be a JSON object of ModelConfig settings, got '{latent_dim: 1}'"):
        ExperimentConfig(delip_model="{latent_dim: 1}")
    with pytest.raises(ValueError, match=r"delip_start: \['method'\] are not InitConfig settings"):  # that is delip_init
        ExperimentConfig(delip_start='{"method": "random"}')
    with pytest.raises(ValueError, match="delip_model: reward_min_log_var must be None or in"):
        ExperimentConfig(delip_model='{"reward_min_log_var": 99.0}')
    with pytest.raises(ValueError, match="unknown methods"):
        ExperimentConfig(methods=("delip", "ppo"))
    with pytest.raises(ValueError, match="unknown variants"):
        ExperimentConfig(variants=("full",))
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")


def test_the_moved_goal_reuses_the_pretraining_and_is_scored_on_its_own_goal(tmp_path):
    out = tmp_path / "sweep"
    args = ["--preset", "tiny", "--out", str(out), "--no-progress", "--exp-eval-episodes", "2",
            "--exp-variants", "rewards-only", "changed-reward", "--exp-methods", "delip", "oracle", "--exp-train-episodes", "10",
            "--exp-delip-guide", '{"rnn_hidden": 12}', "--exp-delip-model", '{"reward_min_log_var": -6.0}']
    assert main(args) == 0
    records = {r["cell_id"]: r for r in read_results(out / "results.jsonl")}
    assert all(r["status"] == "ok" for r in records.values()), [r.get("error") for r in records.values()]
    # one reward-free pretraining serves both variants, trained with the sweep's model and guide settings
    assert sorted(p.name for p in (out / "shared").iterdir()) == ["delip-pretrain-s0"]
    from delip_pyro.checkpoint import load_checkpoint
    from delip_pyro.inference.loading import CHECKPOINT_KIND

    for ckpt in (out / "shared" / "delip-pretrain-s0" / "model.pt", out / "cells" / "rewards-only_delip_n10_s0" / "model.pt"):
        saved = load_checkpoint(ckpt, CHECKPOINT_KIND)
        assert saved["guide_config"]["rnn_hidden"] == 12 and saved["model_config"]["reward_min_log_var"] == -6.0
    goals = {cid: r["config"]["env"]["goal_door"] for cid, r in records.items()}
    assert goals["changed-reward/delip/n10/s0"] == goals["changed-reward/oracle/ref/s0"] == ExperimentConfig().changed_goal_door == 1
    assert goals["rewards-only/delip/n10/s0"] == 2
    (row,) = list(csv.DictReader((out / "moved_goal.csv").open()))  # DELIP at 10 episodes, one seed
    assert (row["method"], row["train_episodes"], row["n_pairs"]) == ("delip", "10", "1")
    moved, standard = records["changed-reward/delip/n10/s0"]["mean_return"], records["rewards-only/delip/n10/s0"]["mean_return"]
    assert float(row["mean_difference"]) == pytest.approx(moved - standard)


def test_summarise_rebuilds_the_tables_from_the_records_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["--preset", "tiny", "--out", str(out), "--no-progress", "--exp-eval-episodes", "2", "--exp-methods", "oracle", "random"]) == 0
    tables = {name: (out / name).read_text() for name in ("summary.csv", "model_quality.csv", "comparison.csv", "moved_goal.csv")}
    records = (out / "results.jsonl").read_text()
    for name in tables:
        (out / name).unlink()
    (out / "return_regret.png").unlink()
    assert main(["--summarise", str(out)]) == 0
    assert {name: (out / name).read_text() for name in tables} == tables
    assert (out / "return_regret.png").exists() and (out / "results.jsonl").read_text() == records
    capsys.readouterr()
    assert main(["--summarise", str(tmp_path / "nothing")]) == 2
    assert "no results.jsonl here" in capsys.readouterr().err


def test_status_prices_a_cell_left_at_its_own_size(tmp_path):
    from dataclasses import asdict

    from delip_pyro.experiments.status import sweep_status

    config = preset("tiny", variants=("full-env",), methods=("drqn",), train_episodes=(10, 20), seeds=(0, 1))
    (tmp_path / "sweep.json").write_text(json.dumps({"config": asdict(config)}))
    done = [(0, 10, 10.0), (0, 20, 100.0), (1, 10, 10.0)]
    (tmp_path / "results.jsonl").write_text("".join(
        json.dumps({"cell_id": f"full-env/drqn/n{n}/s{s}", "variant": "full-env", "method": "drqn", "train_episodes": n,
                    "seed": s, "status": "ok", "wall_seconds": w}) + "\n" for s, n, w in done))
    status = sweep_status(tmp_path)
    assert status["left"] == ["full-env/drqn/n20/s1"]
    assert status["seconds_left"] == 100.0  # seed 0's cell of that size, not the kind's mean of 40


def test_status_names_only_the_shared_builds_that_cells_left_need(tmp_path):
    from dataclasses import asdict

    from delip_pyro.experiments.status import sweep_status

    config = preset("tiny", variants=("rewards-only",), methods=("drqn",), train_episodes=(10,), seeds=(0, 1))
    (tmp_path / "sweep.json").write_text(json.dumps({"config": asdict(config)}))
    (tmp_path / "results.jsonl").write_text(json.dumps(
        {"cell_id": "rewards-only/drqn/n10/s0", "variant": "rewards-only", "method": "drqn", "train_episodes": 10,
         "seed": 0, "status": "ok", "wall_seconds": 5.0}) + "\n")
    status = sweep_status(tmp_path)  # seed 0's pretraining was never built here, but no cell left needs it
    assert status["left"] == ["rewards-only/drqn/n10/s1"] and status["shared_missing"] == ["drqn-pretrain-s1"]


def test_status_counts_a_cell_as_resume_would(tmp_path):
    from dataclasses import asdict

    from delip_pyro.experiments.status import sweep_status

    config = preset("tiny", variants=("full-env",), methods=("drqn",), train_episodes=(10, 20, 30), seeds=(0,))
    (tmp_path / "sweep.json").write_text(json.dumps({"config": asdict(config)}))
    rec = lambda n, status: {"cell_id": f"full-env/drqn/n{n}/s0", "variant": "full-env", "method": "drqn", "train_episodes": n,
                             "seed": 0, "status": status, "wall_seconds": 5.0}
    # n10 failed, then a resumed run finished it; n20 has only failed; n30 finished, and a later
    # record of it failed: --resume skips every cell with a finished record, so n30 is not left
    records = [rec(10, "error"), rec(20, "error"), rec(30, "ok"), rec(10, "ok"), rec(30, "error")]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    status = sweep_status(tmp_path)
    assert status["finished"] == 2 and status["failed"] == ["full-env/drqn/n20/s0"] and status["left"] == ["full-env/drqn/n20/s0"]


def test_a_delip_cell_whose_training_diverged_plans_with_the_kept_checkpoint(tmp_path, monkeypatch):
    from delip_pyro.experiments.methods import run_delip
    from delip_pyro.experiments.sweep import Cell
    from delip_pyro.inference.training import DivergenceError, Trainer

    real_run = Trainer.run

    def diverging_run(self, *args, **kwargs):  # trains, keeps its checkpoint, then reports a divergence
        real_run(self, *args, **kwargs)
        raise DivergenceError(f"training diverged at epoch {self.epoch}; the last good checkpoint {self.out} was kept")

    monkeypatch.setattr(Trainer, "run", diverging_run)
    record = run_delip(Cell("full-env", "delip", 10, 0), preset("tiny", eval_episodes=2), {}, tmp_path)
    assert record["diverged"].startswith("training diverged at epoch") and (tmp_path / "model.pt").exists()
    assert record["episodes"] == 2 and record["model_quality"]["doors_found"] >= 0
