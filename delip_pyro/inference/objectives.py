"""What model learning optimises: the ELBO (Pyro's ``Trace_ELBO``, or its JIT twin), the sleep term of
wake-sleep, the schedules that scale them early on, and the held-out ELBO that training reports.

The wake-sleep objective trains the model by the ELBO and the guide by the sleep phase: maximise
``log q`` of trajectories the current model simulates for the batch's actions.
"""

from __future__ import annotations

from typing import Callable

import torch
from pyro.infer import SVI, JitTrace_ELBO, RenyiELBO, Trace_ELBO

from ..data import TrajectoryDataset, data_tensors
from ..errors import TrainingError


def ramp(epoch: int, start: float, epochs: int) -> float:
    """A schedule factor rising linearly from ``start`` at epoch 0 to 1 at ``epochs`` (1 throughout
    if ``epochs`` is 0): KL annealing and deterministic annealing."""
    if epochs == 0:
        return 1.0
    return min(1.0, start + (1.0 - start) * epoch / epochs)


def elbo_svi(model_fn: Callable, guide_fn: Callable, optim, jit: bool = False, iwae_particles: int = 0) -> SVI:
    """SVI on the ELBO alone: model and guide both follow its gradient (the paper's objective).
    ``iwae_particles`` K > 0: on the importance-weighted bound instead, Pyro's ``RenyiELBO`` with
    alpha 0 (its log-mean-weight is per trajectory: the plate over trajectories is kept)."""
    if iwae_particles:
        return SVI(model_fn, guide_fn, optim, RenyiELBO(alpha=0.0, num_particles=iwae_particles))
    return SVI(model_fn, guide_fn, optim, JitTrace_ELBO() if jit else Trace_ELBO())


def auxiliary_svi(model_fn: Callable, guide_fn: Callable, optim, extra_loss: Callable, weight: float = 1.0) -> SVI:
    """SVI whose step backpropagates the ELBO and ``weight`` times ``extra_loss(act, index, n_total)`` (the
    wake-sleep objective's sleep term, or the exact messages' cross-entropy), and reports the ELBO's
    loss. ``guide_fn`` decides whether the ELBO's gradient reaches the guide."""
    elbo = Trace_ELBO()

    def loss_and_grads(model, guide, obs, act, index, annealing, temper, rew=None, *, n_total):
        elbo_loss = elbo.differentiable_loss(model, guide, obs, act, index, annealing, temper, rew, n_total=n_total)
        (elbo_loss + weight * extra_loss(act, index, n_total)).backward()
        return elbo_loss.detach()

    return SVI(model_fn, guide_fn, optim, loss=elbo.differentiable_loss, loss_and_grads=loss_and_grads)


def grid_reverse_kl(q, grid: torch.Tensor, log_p: torch.Tensor) -> torch.Tensor:
    """``KL(q || p)`` per batch element ``[B]`` for a 1-D ``q`` of batch shape ``[B]`` and ``log p [B, G]``,
    both normalised on ``grid [G]``; differentiable in ``q``'s parameters. It is large wherever ``q`` puts
    mass that ``p`` rules out, which an ELBO's draws see only by chance."""
    on = q.log_prob_on(grid) if hasattr(q, "log_prob_on") else q.log_prob(grid.to(log_p.dtype)[:, None, None]).T
    log_q = torch.log_softmax(on.to(log_p.dtype), -1)  # [B, G]
    return (log_q.exp() * (log_q - log_p)).sum(-1)


def point_mass_guide(states: torch.Tensor, index: torch.Tensor, n_total: int | None = None, annealing=1.0) -> None:
    """A guide's Pyro program that puts the model's latent sites ``s_1 .. s_T`` at ``states [B, T, D]``
    (point masses, so ``log q`` is 0) for the batch ``index [B]`` among ``n_total`` trajectories."""
    import pyro
    import pyro.distributions as dist
    from pyro import poutine

    with pyro.plate("trajectories", n_total or len(index), subsample=index):
        for t in pyro.markov(range(states.shape[1])):
            with poutine.scale(scale=annealing):
                pyro.sample(f"s_{t + 1}", dist.Delta(states[:, t]).to_event(1))


def exact_posterior_svi(model_fn: Callable, optim, draw_paths: Callable, guide_loss: Callable, guide_params: Callable | None = None) -> SVI:
    """SVI whose ELBO takes, as its guide, a point mass at paths drawn from the model's exact
    posterior (``draw_paths(obs, act, rew) -> [B, T, D]``, no gradient), so that the model's gradient is
    that of its exact log-likelihood (Fisher's identity: stochastic EM through ``Trace_ELBO``); each
    step also backpropagates the amortised guide's loss ``guide_loss(paths, obs, act, index, annealing,
    temper, rew, n_total)``. With ``guide_params() -> [Tensor]`` that loss reaches those tensors only,
    so a guide loss that runs the model (the guide's own ELBO) leaves the model's gradient exact."""
    elbo = Trace_ELBO()

    def loss_and_grads(model, guide, obs, act, index, annealing, temper, rew=None, *, n_total):
        paths = draw_paths(obs, act, rew)

        def at_paths(*args, **kwargs):
            point_mass_guide(paths, index, n_total, annealing)

        loss = elbo.differentiable_loss(model, at_paths, obs, act, index, annealing, temper, rew, n_total=n_total)
        loss.backward()
        g_loss = guide_loss(paths, obs, act, index, annealing, temper, rew, n_total)
        g_loss.backward(inputs=None if guide_params is None else guide_params())
        return loss.detach()

    return SVI(model_fn, lambda *a, **k: None, optim, loss=elbo.differentiable_loss, loss_and_grads=loss_and_grads)


def sleep_term(model, guide, actions: torch.Tensor, with_rewards: bool = True) -> torch.Tensor:
    """``-log q(s | o, r, a)`` per trajectory ``[B]`` of episodes the model simulates for the action
    sequences ``actions [B, T]``: the sleep phase's loss. Gradients reach the guide only."""
    states, obs, rew = model.simulate(actions, with_rewards=with_rewards and guide.config.reward_input)
    return -guide.log_prob(states, obs, actions, rew)


def fit_guide(
    model, guide, actions: torch.Tensor, steps: int, batch_size: int = 100, lr: float = 3e-3, with_rewards: bool = True,
    on_step=None,
) -> list[float]:
    """Train only the guide against a fixed model by the sleep objective: each step simulates
    ``batch_size`` episodes for action sequences drawn from ``actions [N, T]`` and maximises
    ``log q`` of their states. Returns the loss per step (nats per time step); ``on_step(loss)`` is
    called after each."""
    def loss():
        act = actions[torch.randint(0, len(actions), (batch_size,))]
        return sleep_term(model, guide, act, with_rewards).mean() / act.shape[1]

    return minimise(guide.parameters(), loss, steps, lr, on_step)


def minimise(params, loss_fn, steps: int, lr: float, on_step=None) -> list[float]:
    """``steps`` Adam steps on ``params`` against ``loss_fn()`` (a fresh batch each call); the losses,
    each passed to ``on_step`` as it comes."""
    opt = torch.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if on_step is not None:
            on_step(losses[-1])
    return losses


@torch.no_grad()
def evaluate_elbo(
    model,
    guide,
    data: TrajectoryDataset,
    seed: int = 0,
    batch_size: int = 100,
    use_rewards: bool | None = None,
    num_particles: int = 1,
) -> float:
    """Held-out ELBO in nats per trajectory step (higher is better); deterministic for a seed.

    ``use_rewards`` (default: when the data hold rewards) switches the reward site; pass False for
    a reward-free (pretrain) model, whose reward net was never trained.
    """
    if use_rewards is None:
        use_rewards = data.has_rewards
    device = next(model.parameters()).device
    obs, act, rew = data_tensors(data, device, with_rewards=True)
    if use_rewards and rew is None:
        raise TrainingError("evaluate_elbo: use_rewards=True but the data hold no rewards")
    state = torch.get_rng_state()
    torch.manual_seed(seed)
    elbo = Trace_ELBO(num_particles=num_particles)
    total = 0.0
    n, T = act.shape
    try:
        for start in range(0, n, batch_size):
            sl = slice(start, start + batch_size)
            r = rew[sl] if rew is not None else None
            total += elbo.loss(
                lambda o, a, r: model.model(o, a, r if use_rewards else None, register=False),
                lambda o, a, r: guide.guide(o, a, r, register=False),
                obs[sl],
                act[sl],
                r,
            )
    finally:
        torch.set_rng_state(state)
    return -total / (n * T)
