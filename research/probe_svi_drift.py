"""Where joint SVI loses the doors: the grid-EM start of one seed saved once, then joint-SVI
variants continued from it epoch by epoch, each epoch's model judged on 300 fresh episodes by the
diagnostic (doors, the model's exact R^2, the guide's, ELBO and exact log-likelihood per step).
Prints one JSON line per (variant, epoch).

    python research/probe_svi_drift.py --seed 2 --variants joint clamp_all lr1e-3 iwae4 --epochs 2 --out runs/drift
    python research/probe_svi_drift.py --seed 0 --layout second --variants joint --epochs 6 --out runs/drift_second
    python research/probe_svi_drift.py --seed 0 --from runs/first0/seed0.pt --variants joint rbound0.1 --epochs 2 --out runs/late

``--from`` continues a trained checkpoint (its epochs count on from the checkpoint's) instead of the start.

Measured: docs/findings.md#does-joint-svi-keep-the-model.
"""

from __future__ import annotations

import argparse
import json
import shutil
import warnings
from pathlib import Path

import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.optim import ClippedAdam

from delip_pyro.data import collect_random
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model
from delip_pyro.envs import LAYOUTS, layout
from delip_pyro.inference.init.grid_em import GridEMConfig
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.training import TrainConfig, Trainer

VARIANTS = {
    "joint": {},
    "freeze_tr": {"freeze_transition_epochs": 1000},
    "lr1e-3": {"lr": 1e-3},
    "clamp_all": {"clamp_epochs": 1000},
    "guide_only": {"freeze_model_epochs": 1000},
    "iwae4": {"elbo": "iwae", "iwae_particles": 4},
    "exact": {"model_states": "exact"},
    "exact_lr3e-4": {"model_states": "exact", "lr": 3e-4},
    "lr3e-4": {"lr": 3e-4},
    "lr1e-4": {"lr": 1e-4},
    "free_tr": {"freeze_transition_epochs": 0},
    "guide_first2": {"freeze_model_epochs": 2},
    # every emission's log-variance floored (ModelConfig.clamp_mode "floor") for the whole run
    "floor-5": {"clamp_epochs": 100000, "model": {"clamp_mode": "floor", "clamp_log_var": -5.0}},
    "floor-4": {"clamp_epochs": 100000, "model": {"clamp_mode": "floor", "clamp_log_var": -4.0}},
    "guide_lr3e-3": {"lr": 3e-4, "guide_lr": 3e-3},
    "guide_lr1e-3": {"lr": 3e-4, "guide_lr": 1e-3},
    # the model's step size decays by this factor per SVI step while the guide's stays: does a guide
    # that can catch up with a slowing model close the gap?
    "model_lrd0.995": {"model_lr_decay": 0.995},
    "model_lrd0.99": {"model_lr_decay": 0.99},
    # the ELBO (model and guide) plus this weight times the guide's -log q of one path per episode
    # from the model's exact posterior (forward KL on real data, as the guide's start), every step
    "elbo+exact1": {"exact_guide_weight": 1.0},
    "elbo+exact0.1": {"exact_guide_weight": 0.1},
    # the maps held (TrainConfig.hold_maps_epochs): the observation and reward means stay the start's
    # while their variances, the transition and the guide learn; then joint
    "maps_held": {"hold_maps_epochs": 1000},
    "maps_held3": {"hold_maps_epochs": 3},
    # every step size ramped linearly from 1/n of its value to all of it over the first n SVI steps
    # (an epoch is 72): does joint SVI keep the doors if its first steps are small?
    "warm72": {"warmup_steps": 72},
    "warm216": {"warmup_steps": 216},
    # the guide's step is the model's own transition times its message (GuideConfig.move "model")
    "model_move": {"guide": {"move": "model"}},
    # the observation and reward nets' means (hidden layers and the last layers' mean rows) take
    # steps this many times smaller than every other parameter's
    "means_step0.1": {"means_step": 0.1},
    "means_step0.3": {"means_step": 0.3},
    # the bounded transition's box moved from the grid's edges (+-20) to +-16, just beyond the wall
    # signals' edges (+-14.8 on the saved starts; the best held-out likelihood of a scan)
    "box16": {"box": 16.0},
    # the transition's log-variance after the start set in the copy: -5 (sd 0.08), the clamp the start
    # ran under (InitConfig.transition_log_var's default), or -3 (sd 0.22), its initial value, which
    # joint SVI took up when the clamp lifted before that default; then held (as the default) or free
    "tr_logvar-5": {"transition_log_var": -5.0},
    "tr_logvar-3": {"transition_log_var": -3.0},
    "tr_logvar-5_free": {"transition_log_var": -5.0, "freeze_transition_epochs": 0},
    # the reward's log-variance bounded below (ModelConfig.reward_min_log_var) in the copy: with --from
    # a trained checkpoint, a bound that comes only after the maps have formed
    "rbound0.1": {"model": {"reward_min_log_var": -4.605}},
    "rbound0.05": {"model": {"reward_min_log_var": -5.991}},
    "rbound0.03": {"model": {"reward_min_log_var": -7.013}},
}


class _ExactGuideTermTrainer(Trainer):
    """delip train's Trainer whose guide also learns, at every step, the model's exact posterior paths."""

    exact_guide_weight = 1.0

    def _make_svi(self):
        elbo, w = Trace_ELBO(), self.exact_guide_weight

        def loss_and_grads(model, guide, obs, act, index, annealing, temper, rew=None, *, n_total):
            loss = elbo.differentiable_loss(model, guide, obs, act, index, annealing, temper, rew, n_total=n_total)
            paths = self._exact_paths(obs, act, rew)
            (loss + w * self._guide_path_loss(paths, obs, act, rew, n_total)).backward()
            return loss.detach()

        return SVI(self._model_fn, self._guide_fn, self.optim, loss=elbo.differentiable_loss, loss_and_grads=loss_and_grads)


class _ModelDecayTrainer(Trainer):
    """delip train's Trainer with the model's parameters (not the guide's) on a decaying step size."""

    model_lr_decay = 1.0

    def _make_optim(self):
        c = self.config
        args = {"lr": self.schedule.lr, "betas": (c.beta1, c.beta2), "weight_decay": c.weight_decay, "clip_norm": c.clip_norm}
        return ClippedAdam(lambda name: dict(args, lrd=1.0 if name.startswith("delip_guide") else self.model_lr_decay))


class _WarmupTrainer(Trainer):
    """delip train's Trainer whose step sizes ramp up linearly over its first ``warmup_steps`` steps."""

    warmup_steps = 1

    def _svi_step(self, idx, ann, temper):
        loss = super()._svi_step(idx, ann, temper)
        w = min(1.0, (self.step + 1) / self.warmup_steps)  # the next step's share of the step size
        for opt in self.optim.optim_objs.values():
            for group in opt.param_groups:
                group["lr"] = group.setdefault("full_lr", group["lr"] / min(1.0, self.step / self.warmup_steps)) * w
        return loss

    def _make_optim(self):
        optim = super()._make_optim()
        # the first step at 1/n of the step size (a resumed run's saved step sizes replace it)
        optim.pt_optim_args = _scaled(optim.pt_optim_args, 1 / self.warmup_steps)
        return optim


class _SlowMeansTrainer(Trainer):
    """delip train's Trainer whose observation and reward means move ``means_step`` times as far per step."""

    means_step = 1.0

    def _mean_parts(self):
        """``(tensor, row mask or None)`` of every parameter that sets the two nets' means."""
        for net, n_means in ((self.model.observation, self.model.obs_dim), (self.model.reward, 1)):
            for i, layer in enumerate(m for m in net if isinstance(m, torch.nn.Linear)):
                last = i == 2
                for p in (layer.weight, layer.bias):
                    yield p, (torch.arange(p.shape[0]) < n_means) if last else None

    def _svi_step(self, idx, ann, temper):
        before = [p.detach().clone() for p, _ in self._mean_parts()]
        loss = super()._svi_step(idx, ann, temper)
        with torch.no_grad():
            for (p, rows), old in zip(self._mean_parts(), before):
                moved = old + self.means_step * (p - old)
                if rows is None:
                    p.copy_(moved)
                else:
                    p[rows] = moved[rows]
        return loss


def _scaled(args, factor):
    """Pyro optimiser arguments (a dict, or a function of the parameter's name) with ``lr`` times ``factor``."""
    if callable(args):
        return lambda name: _scaled(args(name), factor)
    return dict(args, lr=args["lr"] * factor)


def judge(ck: Path, held, seed: int) -> dict:
    """The diagnostic's headline figures for the checkpoint ``ck``."""
    model, guide, _ = load_model_and_guide(ck)
    r = evaluate_model(model, guide, held, DiagnosticConfig(iwae_particles=0, k_steps=(1,)), seed=seed)
    return {"doors": r["doors_found"], "spurious": r["spurious_door_regions"], "goal": r["goal_reward_found"],
            "r2": round(r["alignment"]["r2_position_on_latent"], 3), "guide_r2": round(r["alignment"]["guide_r2_position_on_latent"], 3), "guide_mean_r2": round(r["alignment"]["guide_posterior_mean_r2"], 3),
            "elbo": round(r["heldout_elbo_per_step"], 3), "exact": round(r["heldout_log_likelihood_per_step"], 3)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=["joint", "clamp_all", "lr1e-3", "iwae4"], choices=sorted(VARIANTS))
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--out", default="runs/drift")
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="task", help="the task's doors, or doors at -9, -2, 5, 10 with the goal at index 3")
    p.add_argument("--grid", default="{}", help="JSON of GridEMConfig overrides (the start)")
    p.add_argument("--from", dest="source", default=None, help="continue this trained checkpoint instead of the start")
    args = p.parse_args(argv)
    env = layout(args.layout)
    grid = GridEMConfig(**json.loads(args.grid))
    warnings.filterwarnings("ignore")
    out = Path(args.out) / f"s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    data = collect_random(8000, seed=args.seed, config=env)
    held = collect_random(300, seed=HELDOUT_SEED_OFFSET + args.seed, config=env)
    start = out / "start.pt"
    if args.source:
        shutil.copy(args.source, start)
    elif not start.exists():  # the start alone: delip train's, saved before any SVI step
        Trainer(data, out / "partial.pt", args.seed, progress=False, force=True, grid_config=grid).save()
        shutil.move(out / "partial.pt", start)
    first = torch.load(start, weights_only=False)["epoch"] if args.source else 0
    print(json.dumps({"seed": args.seed, "variant": "start", "epoch": first, **judge(start, held, args.seed)}), flush=True)
    for v in args.variants:
        ck = out / f"{v}.pt"
        shutil.copy(start, ck)
        train = dict(VARIANTS[v])
        if {"model", "guide", "box", "transition_log_var"} & train.keys():  # the start changed in the copy: a clamp, the guide's move, the box
            saved = torch.load(ck, weights_only=False)
            for part in ("model", "guide"):
                saved[f"{part}_config"].update(train.pop(part, {}))
            if "box" in train:
                b = train.pop("box")
                saved["model_state"]["transition.low"].fill_(-b)
                saved["model_state"]["transition.high"].fill_(b)
            if "transition_log_var" in train:
                saved["model_state"]["transition.log_var"].fill_(train.pop("transition_log_var"))
            torch.save(saved, ck)
        trainer = Trainer
        if "model_lr_decay" in train:
            trainer = type("T", (_ModelDecayTrainer,), {"model_lr_decay": train.pop("model_lr_decay")})
        if "warmup_steps" in train:
            trainer = type("T", (_WarmupTrainer,), {"warmup_steps": train.pop("warmup_steps")})
        if "means_step" in train:
            trainer = type("T", (_SlowMeansTrainer,), {"means_step": train.pop("means_step")})
        if "exact_guide_weight" in train:
            trainer = type("T", (_ExactGuideTermTrainer,), {"exact_guide_weight": train.pop("exact_guide_weight")})
        for epoch in range(first + 1, first + args.epochs + 1):
            tr = trainer(data, ck, args.seed, config=TrainConfig(max_steps=0, max_epochs=epoch, checkpoint_every=1, **train), progress=False, resume=True)
            tr.run()
            print(json.dumps({"seed": args.seed, "variant": v, "epoch": epoch, "step": tr.step, **judge(ck, held, args.seed)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
