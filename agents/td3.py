"""TD3 (Fujimoto et al., 2018) as the paper's authors ran it, with an action mask for curricula.

Differences from textbook TD3, all from the authors' code (docs/reference.md, "TD3 as the
authors ran it"):
- the actor loss uses the *second* critic, ``-Q2(s, pi(s))``;
- ``learn_mask`` marks the action dimensions the agent controls. Masked dimensions are driven by a
  scripted controller; the critics see the applied action there and the actor gets no gradient
  through them.

:meth:`TD3.update` is the TD3 core in the shape of CleanRL's ``td3_continuous_action.py``; what
this project adds to the actor's loss are named terms (:meth:`TD3.actor_loss_terms`), and the
actor's moving average is a post-update hook.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from rsl_rl.modules import MLP
from torch import nn

from agents.config import LearnerSettings, TD3BCConfig, TD3Config
from agents.optim import adam_step, check_finite, clear_grads
from agents.replay import Batch
from agents.symmetric import mirror_symmetric

ActorLossTerm = Callable[[Batch, torch.Tensor, torch.Tensor], torch.Tensor]
"""One named term of the actor's loss: (batch, pi (B, act_dim), q (B, 1)) -> a scalar."""

IMITATION_MARGIN = 0.02
"""``TD3.imitate`` fits targets inside [-0.98, 0.98] (half-range units). An exact -1 (a brake
of 0, which a speed controller gives in most states) drove pre-activations to about -7.6,
where tanh' is ~1e-6; at 0.98 it is 0.04. The cost: an applied brake of at least 0.01 after
a warm start, which TD3 is free to take back to 0."""


class TD3:
    """Twin Delayed DDPG with a deterministic tanh actor mapped onto the action box.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        action_low, action_high: action bounds, shape (act_dim,) (scalars broadcast).
        config: hyperparameters; ``config.tau`` and ``config.exploration_noise`` only seed the
            mutable attributes ``tau`` and ``exploration_noise`` that schedules change.
        learn_mask: per action dimension, True where the agent controls it (default: all).
        seed: seeds the network initialisation and the agent's own random streams
            (``update_generator``: target smoothing noise, ``act_generator``: exploration
            noise, ``sample_generator``: for the trainer's replay sampling). The global torch
            RNG is left untouched.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: Sequence[float] | np.ndarray | float,
        action_high: Sequence[float] | np.ndarray | float,
        config: TD3Config,
        learn_mask: Sequence[bool] | None = None,
        seed: int = 0,
        mirror_signs: tuple[Sequence[float], Sequence[float]] | None = None,
    ) -> None:
        self.config = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = torch.device(config.device)
        low = np.broadcast_to(np.asarray(action_low, dtype=np.float64), (act_dim,)).copy()
        high = np.broadcast_to(np.asarray(action_high, dtype=np.float64), (act_dim,)).copy()
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
            raise ValueError(f"need finite action bounds with low < high, got {low}, {high}")
        as_t = dict(dtype=torch.float32, device=self.device)
        self.action_low = torch.as_tensor(low, **as_t)
        self.action_high = torch.as_tensor(high, **as_t)
        # The actor's tanh output u in [-1, 1] maps to centre + half_range * u; noise std and
        # clip are in units of half_range, so 1.0 means "half the box" in every dimension.
        self.half_range = (self.action_high - self.action_low) / 2
        self.centre = (self.action_high + self.action_low) / 2

        init_seed, update_seed, act_seed, sample_seed = (
            int(s) for s in np.random.SeedSequence(seed).generate_state(4)
        )
        with torch.random.fork_rng(devices=[]):  # weights from `seed`, global RNG untouched
            torch.manual_seed(init_seed)
            self.actor = MLP(
                obs_dim, act_dim, config.actor_hidden, activation="relu", last_activation="tanh"
            )
            self.critic1 = MLP(obs_dim + act_dim, 1, config.critic_hidden, activation="relu")
            self.critic2 = MLP(obs_dim + act_dim, 1, config.critic_hidden, activation="relu")
        if config.mirror_symmetry != "none":
            self.actor, self.critic1, self.critic2 = mirror_symmetric(
                (self.actor, self.critic1, self.critic2),
                mirror_signs,
                obs_dim,
                self.centre.cpu().numpy(),
                critics=config.mirror_symmetry == "actor_critic",
            )
        for net in (self.actor, self.critic1, self.critic2):
            net.to(self.device)
        # The actor before its tanh, sharing its modules: update() reads the pre-activation
        # for the saturation penalty (actor_preactivation). rsl-rl's MLP cannot be sliced.
        self._actor_body = nn.Sequential(*list(self.actor)[:-1])
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic1_target = copy.deepcopy(self.critic1).requires_grad_(False)
        self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False)

        # Fused Adam: one kernel per step instead of a dozen small ones; about 20% off a CPU
        # update with these small nets. Same algorithm, so results match plain Adam to rounding.
        fused = self.device.type in ("cpu", "cuda")
        self.actor_optim = torch.optim.Adam(
            self.actor.parameters(), lr=config.actor_lr, fused=fused
        )
        self.critic_optim = torch.optim.Adam(
            [*self.critic1.parameters(), *self.critic2.parameters()],
            lr=config.critic_lr,
            fused=fused,
        )
        self.update_generator = torch.Generator(self.device).manual_seed(update_seed)
        self.act_generator = torch.Generator(self.device).manual_seed(act_seed)
        self.sample_generator = torch.Generator(self.device).manual_seed(sample_seed)

        self.tau: float = config.tau
        # TD3Config.actor_preactivation; a curriculum stage may change it, as it does tau.
        self.actor_preactivation: float = config.actor_preactivation
        self.exploration_noise: float = config.exploration_noise
        self._noise_scale = torch.ones(act_dim, device=self.device)
        self._noise_rho_values = (0.0,) * act_dim
        self._noise_rho = torch.zeros(act_dim, device=self.device)
        self._noise_state: torch.Tensor | None = None  # (n, act_dim), the AR(1) noise's last draw
        # TD3+BC (Fujimoto & Gu, 2021) weight alpha; None is plain TD3. A curriculum sets it
        # for a stage whose new actions must not run away from the data the critic knows.
        self.bc_alpha: float | None = None
        self._bc_mask = torch.ones(act_dim, dtype=torch.bool, device=self.device)
        # A frozen copy of the actor that TD3+BC pulls the policy towards instead of the stored
        # actions (set_bc_anchor); None: the batch's bc_action, or else its stored action.
        self.bc_anchor: nn.Module | None = None
        # An exponential moving average of the actor's weights, which evaluations drive
        # (start_actor_average); None: they drive the actor.
        self.actor_average: nn.Module | None = None
        self.average_rate = 0.0
        self.average_judged = True
        # Called after every gradient step, in order (the actor's moving average, when kept).
        self.post_update_hooks: list[Callable[[], None]] = []
        self.num_updates = 0  # gradient steps taken (critic updates)
        self.set_learn_mask([True] * act_dim if learn_mask is None else learn_mask)
        # A run-time switch, not state: while True, update() trains the critics alone (the actor
        # is frozen). The curriculum sets it from the stage's progress before every iteration.
        self.freeze_actor = False
        # Fixed parameter lists for update(): the actor's backward is limited to the actor's
        # weights, and the three soft updates are one foreach lerp. load_state_dict copies into
        # these same tensors, so the lists stay valid.
        self._actor_params = list(self.actor.parameters())
        self._critic_params = [*self.critic1.parameters(), *self.critic2.parameters()]
        self._target_params = [
            p for m in (self.actor_target, self.critic1_target, self.critic2_target)
            for p in m.parameters()
        ]  # fmt: skip
        self._online_params = [
            p for m in (self.actor, self.critic1, self.critic2) for p in m.parameters()
        ]

    # ------------------------------------------------------------------ mask

    @property
    def learn_mask(self) -> tuple[bool, ...]:
        """Per action dimension, True where the agent controls it."""
        return tuple(bool(m) for m in self._learn_mask.tolist())

    @property
    def bc_mask(self) -> tuple[bool, ...]:
        """The action dimensions TD3+BC's (pi - a)^2 term pulls towards its reference, within
        the learned ones."""
        return tuple(bool(m) for m in self._bc_mask.tolist())

    @bc_mask.setter
    def bc_mask(self, mask: Sequence[bool]) -> None:
        if len(mask) != self.act_dim:
            raise ValueError(f"bc_mask must be {self.act_dim} booleans, got {mask!r}")
        self._bc_mask = torch.as_tensor([bool(m) for m in mask], device=self.device)

    @property
    def noise_scale(self) -> tuple[float, ...]:
        """Per action dimension, the multiple of ``exploration_noise`` that act() explores with
        when given it (all ones by default)."""
        return tuple(float(v) for v in self._noise_scale.tolist())

    @noise_scale.setter
    def noise_scale(self, scale: Sequence[float]) -> None:
        if len(scale) != self.act_dim or min(scale) < 0:
            raise ValueError(f"noise_scale must be {self.act_dim} values >= 0, got {scale!r}")
        self._noise_scale = torch.as_tensor([float(v) for v in scale], device=self.device)

    @property
    def noise_correlation(self) -> tuple[float, ...]:
        """Per action dimension, the step-to-step correlation rho in [0, 1) of the exploration
        noise (all zeros, independent draws, by default). With rho > 0 the noise is a
        stationary AR(1) process, the discrete Ornstein-Uhlenbeck process, with the same std
        and a correlation time of about 1 / (1 - rho) steps: an action whose one-step effect is
        small (a speed command) then explores stretches of a different speed, not a jitter
        that averages out. Hand-written: five lines, where no library noise is vectorised over
        envs in torch."""
        return self._noise_rho_values

    @noise_correlation.setter
    def noise_correlation(self, rho: Sequence[float]) -> None:
        if len(rho) != self.act_dim or min(rho) < 0 or max(rho) >= 1:
            raise ValueError(
                f"noise_correlation must be {self.act_dim} values in [0, 1), got {rho!r}"
            )
        self._noise_rho_values = tuple(float(v) for v in rho)
        self._noise_rho = torch.as_tensor(self._noise_rho_values, device=self.device)
        self._noise_state = None

    def set_learn_mask(self, mask: Sequence[bool]) -> None:
        """Change which action dimensions the agent learns (e.g. on a curriculum promotion).

        Masked outputs get exactly zero gradient. Adam's running moments from earlier, unmasked
        training can still nudge their last-layer rows; that is harmless because masked outputs
        are replaced by the controller's values everywhere they are used.
        """
        m = np.asarray(mask)
        if m.shape != (self.act_dim,) or m.dtype != np.bool_:
            raise ValueError(f"learn_mask must be {self.act_dim} booleans, got {mask!r}")
        self._learn_mask = torch.as_tensor(m, device=self.device)

    def set_bc_anchor(self, anchor: bool) -> None:
        """Hold TD3+BC near the actor as it is now (a frozen copy) rather than near the
        stored actions, which follow the actor wherever it drifts; False drops the anchor."""
        self.bc_anchor = copy.deepcopy(self.actor).requires_grad_(False) if anchor else None

    def start_actor_average(self, horizon: int | None, judged: bool = True) -> None:
        """Keep a moving average of the actor's weights from now on, each gradient step moving
        it 1/``horizon`` of the way to the actor (the actor frozen, it stays). ``judged``:
        evaluations drive it (:meth:`evaluate_act`); else they drive the actor, and the average
        is there for :meth:`average_act`. None drops it."""
        if horizon is None:
            self.actor_average, self.average_rate, self.average_judged = None, 0.0, True
            self.post_update_hooks = []
            return
        self.actor_average = copy.deepcopy(self.actor).requires_grad_(False)
        self.average_rate = 1.0 / horizon
        self.average_judged = judged
        self.post_update_hooks = [self._move_actor_average]

    def average_moved(self) -> bool:
        """Whether a moving average is kept and differs from the actor (while the actor is
        frozen, as on a stage's entry, the two are the same weights)."""
        if self.actor_average is None:
            return False
        pairs = zip(self.actor_average.parameters(), self.actor.parameters(), strict=True)
        return not all(torch.equal(a, b) for a, b in pairs)

    def adopt_actor_average(self) -> None:
        """Make the average the actor (and its target), and stop averaging: what a stage
        judged its evaluations on is what it hands over. An average that evaluations did not
        drive is dropped instead. No-op without an average."""
        if self.actor_average is None:
            return
        if self.average_judged:
            self.actor.load_state_dict(self.actor_average.state_dict())
            self.actor_target.load_state_dict(self.actor_average.state_dict())
        self.start_actor_average(None)

    def configure(self, settings: LearnerSettings, bc: TD3BCConfig | None = None) -> None:
        """Take a curriculum stage's settings (``RunConfig.learner_settings``) and its TD3+BC
        (None: plain TD3). A None exploration_noise, tau, noise scale or correlation leaves
        the agent's own; a correlation equal to the one in force keeps its noise processes
        going. Safe to repeat with the same settings (a resumed stage does)."""
        if settings.exploration_noise is not None:
            self.exploration_noise = settings.exploration_noise
        if settings.tau is not None:
            self.tau = settings.tau
        scale, rho = settings.exploration_noise_scale, settings.exploration_noise_correlation
        for key, values in (
            ("exploration_noise_scale", scale),
            ("exploration_noise_correlation", rho),
        ):
            if values is not None and len(values) != self.act_dim:
                raise ValueError(
                    f"{key} has {len(values)} values for the agent's {self.act_dim} actions"
                )
        if scale is not None:
            self.noise_scale = scale
        if rho is not None and tuple(rho) != self.noise_correlation:
            self.noise_correlation = rho
        if settings.actor_preactivation is not None:
            self.actor_preactivation = settings.actor_preactivation
        self.bc_alpha = None if bc is None else bc.alpha
        steer_only = bc is not None and bc.actions == "steer"
        self.bc_mask = (True,) + (not steer_only,) * (self.act_dim - 1)

    def set_lr_scale(self, scale: float) -> None:
        """Set both learning rates to ``scale`` x the configured ones (a schedule's step)."""
        for optim, lr in (
            (self.actor_optim, self.config.actor_lr),
            (self.critic_optim, self.config.critic_lr),
        ):
            for group in optim.param_groups:
                group["lr"] = lr * scale

    # ------------------------------------------------------------------ acting

    def pre_activation(self, obs: torch.Tensor) -> torch.Tensor:
        """The online actor's output before its tanh, (B, obs_dim) -> (B, act_dim); where its
        magnitude is past ~3 the tanh is flat and the critics' gradient cannot move it."""
        return self._actor_body(obs)

    def _policy(self, actor: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Actor output mapped onto the action box, (B, obs_dim) -> (B, act_dim)."""
        return self.centre + self.half_range * actor(obs)

    @torch.no_grad()
    def act(self, obs: np.ndarray, noise_std: float) -> np.ndarray:
        """Actions for a batch of observations, (n, obs_dim) -> (n, act_dim) float64.

        ``noise_std`` is the Gaussian exploration std in units of half the action range
        (pass ``self.exploration_noise`` to explore, 0 for the deterministic policy); the result
        is clipped to the bounds. Masked dimensions are returned too; the env replaces them.
        Under :attr:`noise_correlation` row i of ``obs`` keeps its own noise process from call
        to call (env i of a vector env); a batch of another size starts them afresh.
        """
        a = self._policy(self.actor, self._obs_tensor(obs))
        if noise_std > 0:
            noise = torch.randn(a.shape, generator=self.act_generator, device=self.device)
            if max(self._noise_rho_values) > 0:
                last = self._noise_state
                if last is not None and last.shape == noise.shape:
                    rho = self._noise_rho
                    noise = rho * last + torch.sqrt(1 - rho * rho) * noise
                self._noise_state = noise
            std = noise_std * self._noise_scale * self.half_range
            a = (a + std * noise).clamp(self.action_low, self.action_high)
        return a.cpu().numpy().astype(np.float64)

    @torch.no_grad()
    def evaluate_act(self, obs: np.ndarray) -> np.ndarray:
        """The noise-free policy evaluations drive, (n, obs_dim) -> (n, act_dim) float64: the
        actor's moving average while one is kept and judged (:meth:`start_actor_average`),
        else the actor."""
        judged = self.actor_average is not None and self.average_judged
        return self._noise_free(self.actor_average if judged else self.actor, obs)

    @torch.no_grad()
    def average_act(self, obs: np.ndarray) -> np.ndarray:
        """The noise-free action of the actor's moving average, (n, obs_dim) -> (n, act_dim)
        float64; RuntimeError when none is kept."""
        return self._noise_free(self._kept_average(), obs)

    def policy_digest(self, average: bool = False) -> str:
        """A fingerprint of what :meth:`evaluate_act` (with ``average``, :meth:`average_act`)
        computes: its weights and the action-box mapping. Equal digests drive alike, so a
        deterministic evaluation of one need not be driven again (curriculum's runner)."""
        judged = self.actor_average is not None and self.average_judged
        module = self._kept_average() if average or judged else self.actor
        h = hashlib.blake2b(digest_size=16)
        for t in (*module.state_dict().values(), self.centre, self.half_range):
            h.update(t.detach().cpu().numpy().tobytes())
        return h.hexdigest()

    def _kept_average(self) -> nn.Module:
        if self.actor_average is None:
            raise RuntimeError("no actor average is kept (start_actor_average)")
        return self.actor_average

    def _noise_free(self, actor: nn.Module, obs: np.ndarray) -> np.ndarray:
        return self._policy(actor, self._obs_tensor(obs)).cpu().numpy().astype(np.float64)

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        """A batch of observations as a float32 tensor, (n, obs_dim); ValueError otherwise."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        if o.ndim != 2 or o.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape (n, {self.obs_dim}), got {tuple(o.shape)}")
        return o

    # ------------------------------------------------------------------ learning

    def _target_action(self, next_obs: torch.Tensor, applied: torch.Tensor) -> torch.Tensor:
        """Target policy smoothing: pi_targ(s') + clipped noise, clipped to the box, (B, act_dim).

        Masked dimensions take ``applied``, the action the controller applied at s' (the
        batch's ``next_action``): the target actor's output there is a value the car would
        never receive.
        """
        a = self._policy(self.actor_target, next_obs)
        eps = torch.randn(a.shape, generator=self.update_generator, device=self.device)
        noise = (eps * self.config.policy_noise).clamp(
            -self.config.noise_clip, self.config.noise_clip
        )
        a = (a + noise * self.half_range).clamp(self.action_low, self.action_high)
        return torch.where(self._learn_mask, a, applied)

    def update(self, batch: Batch) -> dict[str, float | None]:
        """One TD3 gradient step on ``batch``; every ``policy_delay``-th step also updates the
        actor on :meth:`actor_loss_terms` (unless ``freeze_actor``) and soft-updates all three
        target networks with the current ``self.tau``; then the post-update hooks run.

        Returns critic_loss (sum of both critics' MSE), actor_loss (None on steps without an
        actor update), q1_mean and q2_mean (mean Q of the batch's actions, reward units).

        Raises FloatingPointError if a loss is not finite, before that loss's optimiser steps.
        The critic check comes first, so then nothing has changed; if only the actor loss is
        non-finite, this step's (finite-loss) critic update has already been applied.
        """
        cfg = self.config
        step = self.num_updates + 1
        obs, next_obs, action = batch.obs, batch.next_obs, batch.action

        with torch.no_grad():
            applied_next = action if batch.next_action is None else batch.next_action
            next_action = self._target_action(next_obs, applied_next)
            target_in = torch.cat([next_obs, next_action], dim=-1)
            q_next = torch.min(self.critic1_target(target_in), self.critic2_target(target_in))
            # Truncation is not stored as done, so truncated transitions bootstrap. An n-step
            # batch carries its own discount, gamma^m for the m steps its reward sums.
            discount = cfg.gamma if batch.discount is None else batch.discount
            y = batch.reward + discount * (1.0 - batch.terminated) * q_next.squeeze(-1)

        critic_in = torch.cat([obs, action], dim=-1)
        q1 = self.critic1(critic_in).squeeze(-1)
        q2 = self.critic2(critic_in).squeeze(-1)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        critic_loss_value = critic_loss.item()  # one read serves the check and the result
        check_finite("critic", critic_loss_value, step)
        clear_grads(self._critic_params)
        critic_loss.backward()
        adam_step(self.critic_optim)

        actor_loss_value = None
        if step % cfg.policy_delay == 0:
            # Nothing to learn (and no Adam drift) when all masked or the actor is frozen.
            if self._learn_mask.any() and not self.freeze_actor:
                actor_loss = self._actor_loss(batch)
                actor_loss_value = actor_loss.item()
                check_finite("actor", actor_loss_value, step)
                # Gradients for the actor only: critic2's weight gradients would be computed and
                # thrown away (its grads are cleared before the next critic step anyway).
                clear_grads(self._actor_params)
                actor_loss.backward(inputs=self._actor_params)
                adam_step(self.actor_optim)
            with torch.no_grad():  # Polyak averaging of all three pairs in one foreach call
                torch._foreach_lerp_(self._target_params, self._online_params, self.tau)
        for hook in self.post_update_hooks:
            hook()

        self.num_updates = step
        return {
            "critic_loss": critic_loss_value,
            "actor_loss": actor_loss_value,
            "q1_mean": q1.mean().item(),
            "q2_mean": q2.mean().item(),
        }

    # ------------------------------------------------------------------ the actor's loss

    def actor_loss_terms(self) -> list[tuple[str, ActorLossTerm]]:
        """The actor loss's named terms (ActorLossTerm), summed in this order: ``q``, TD3's
        -mean Q, or under TD3+BC (``bc_alpha`` set) ``td3_bc_q``, -alpha * mean Q / mean|Q|,
        and ``td3_bc``, the squared gap to the reference; then, while ``actor_preactivation``
        > 0, ``pre_tanh``, the pre-tanh penalty."""
        if self.bc_alpha is None:
            terms: list[tuple[str, ActorLossTerm]] = [("q", self._q_term)]
        else:
            terms = [("td3_bc_q", self._td3_bc_q_term), ("td3_bc", self._td3_bc_term)]
        if self.actor_preactivation > 0:
            terms.append(("pre_tanh", self._pre_tanh_term))
        return terms

    def _actor_loss(self, batch: Batch) -> torch.Tensor:
        """The sum of :meth:`actor_loss_terms` on ``batch``, a scalar."""
        # Masked dims carry the stored applied action, a constant: zero gradient there.
        pi = torch.where(self._learn_mask, self._policy(self.actor, batch.obs), batch.action)
        q = self.critic2(torch.cat([batch.obs, pi], dim=-1))
        (_, first), *rest = self.actor_loss_terms()
        loss = first(batch, pi, q)
        for _, term in rest:
            loss = loss + term(batch, pi, q)
        return loss

    def _q_term(self, batch: Batch, pi: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return -q.mean()

    def _td3_bc_q_term(self, batch: Batch, pi: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """-lambda Q with lambda = alpha / mean|Q| (a constant: no gradient through it)."""
        lam = self.bc_alpha / q.abs().mean().detach().clamp_min(1e-6)
        return -lam * q.mean()

    def _td3_bc_term(self, batch: Batch, pi: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Mean squared gap, in half-range units, between the policy's actions and the
        reference in the dimensions learned and under ``bc_mask``: the frozen ``bc_anchor``'s
        action when one is kept, else the batch's ``bc_action``, else its stored action."""
        if self.bc_anchor is not None:
            with torch.no_grad():
                near = self._policy(self.bc_anchor, batch.obs)
        else:
            near = batch.action if batch.bc_action is None else batch.bc_action
        pulled = self._learn_mask & self._bc_mask
        gap = ((pi - near) / self.half_range)[:, pulled]
        return gap.square().mean()

    def _pre_tanh_term(self, batch: Batch, pi: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``actor_preactivation`` x the mean squared pre-tanh output of the learned dimensions
        (a second pass through the actor, only while the term is on)."""
        pre = self.pre_activation(batch.obs)[:, self._learn_mask]
        saturation = pre.square().mean()
        return self.actor_preactivation * saturation

    def _move_actor_average(self) -> None:
        """Post-update hook: the actor's moving average 1/horizon of the way to the actor
        (not while the actor is frozen: the two would be the same weights)."""
        if self.freeze_actor:
            return
        with torch.no_grad():
            average = list(self.actor_average.parameters())
            torch._foreach_lerp_(average, self._actor_params, self.average_rate)

    def imitate(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        dims: Sequence[bool],
        gradient_steps: int,
        batch_size: int = 256,
        lr: float = 1e-3,
        margin: float = IMITATION_MARGIN,
    ) -> float:
        """Supervised warm start: fit the actor's outputs in ``dims`` to ``action``.

        Used when a curriculum unmasks actions a controller drove: the actor then starts from
        what the controller did (the conditional mean over the stored states) instead of from
        outputs that never got a gradient. Outputs outside ``dims`` are kept at what the actor
        gives now. A temporary Adam does the fitting, so the carried-over actor optimiser state
        is untouched; the target actor is set to the result.

        Args:
            obs: (n, obs_dim) states, e.g. the replay buffer's.
            action: (n, act_dim) actions applied in those states.
            dims: act_dim booleans, True where the actor is fitted to ``action``.
            gradient_steps, batch_size, lr: the regression's budget, batch and Adam rate.
            margin: targets are kept within ``1 - margin`` of the tanh's bounds (in half-range
                units), so a target on a bound does not drive the pre-activation towards
                infinity, where the tanh's slope, and every later gradient, vanishes.

        Returns the last batch's mean squared error, in units of half the action range squared.
        """
        fit = torch.as_tensor(np.asarray(dims, dtype=bool), device=self.device)
        if fit.shape != (self.act_dim,):
            raise ValueError(f"dims must be {self.act_dim} booleans, got {dims!r}")
        if len(obs) == 0:
            raise ValueError("imitate needs at least one state")
        with torch.no_grad():
            target = torch.where(fit, action, self._policy(self.actor, obs))
            bound = 1.0 - margin
            target = ((target - self.centre) / self.half_range).clamp(-bound, bound)
        optim = torch.optim.Adam(self.actor.parameters(), lr=lr)
        loss_value = float("nan")
        for _ in range(gradient_steps):
            idx = torch.randint(
                len(obs), (batch_size,), generator=self.sample_generator, device=self.device
            )
            loss = F.mse_loss(self.actor(obs[idx]), target[idx])
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            loss_value = loss.item()
        check_finite("imitation", loss_value, self.num_updates)
        self.actor_target.load_state_dict(self.actor.state_dict())
        return loss_value

    # ------------------------------------------------------------------ persistence

    def non_finite_modules(self) -> list[str]:
        """Names of the networks holding a NaN or inf weight (none after any update: a
        non-finite loss is refused before the optimiser steps)."""
        return [
            name
            for name in self._MODULES
            if not all(torch.isfinite(p).all() for p in getattr(self, name).parameters())
        ]

    _MODULES = ("actor", "actor_target", "critic1", "critic2", "critic1_target", "critic2_target")
    _OPTIMS = ("actor_optim", "critic_optim")
    _GENERATORS = ("update_generator", "act_generator", "sample_generator")

    def state_dict(self, average_as_actor: bool = False) -> dict[str, Any]:
        """Snapshot (deep copy) of networks, targets, optimisers, RNG streams, counters, tau,
        the pre-activation weight, exploration noise, learn mask, TD3+BC anchor and actor
        average; loadable with ``torch.load(weights_only=True)``. ``average_as_actor``: the
        actor and its target are the actor's moving average (a stage handing it over)."""
        average = self.actor_average
        state: dict[str, Any] = {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": self.action_low.cpu(),
            "action_high": self.action_high.cpu(),
            "num_updates": self.num_updates,
            "tau": float(self.tau),
            "actor_preactivation": float(self.actor_preactivation),
            "exploration_noise": float(self.exploration_noise),
            "noise_scale": list(self.noise_scale),
            "noise_correlation": list(self.noise_correlation),
            "noise_state": None if self._noise_state is None else self._noise_state.cpu(),
            "bc_alpha": self.bc_alpha,
            "bc_mask": list(self.bc_mask),
            "learn_mask": list(self.learn_mask),
            "bc_anchor": None if self.bc_anchor is None else self.bc_anchor.state_dict(),
            "actor_average": None if average is None else average.state_dict(),
            "average_rate": self.average_rate,
            "average_judged": self.average_judged,
        }
        for name in (*self._MODULES, *self._OPTIMS):
            state[name] = getattr(self, name).state_dict()
        for name in self._GENERATORS:
            state[name] = getattr(self, name).get_state()
        if average_as_actor:
            state["actor"] = state["actor_target"] = self._kept_average().state_dict()
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; ValueError if dimensions, bounds or network sizes differ."""
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(
                f"checkpoint is for obs_dim={state['obs_dim']}, act_dim={state['act_dim']}; "
                f"this agent has {self.obs_dim}, {self.act_dim}"
            )
        for key in ("action_low", "action_high"):
            if not torch.equal(state[key].cpu(), getattr(self, key).cpu()):
                raise ValueError(
                    f"checkpoint {key} {state[key].tolist()} differs from this agent's "
                    f"{getattr(self, key).tolist()}"
                )
        for name in self._MODULES:
            try:
                getattr(self, name).load_state_dict(state[name])
            except RuntimeError as e:  # size mismatch: the config's hidden widths differ
                raise ValueError(f"checkpoint '{name}' does not fit this agent: {e}") from None
        for name in self._OPTIMS:
            getattr(self, name).load_state_dict(state[name])
        for name in self._GENERATORS:
            getattr(self, name).set_state(state[name])
        self.num_updates = int(state["num_updates"])
        self.tau = float(state["tau"])
        self.actor_preactivation = float(state["actor_preactivation"])
        self.exploration_noise = float(state["exploration_noise"])
        self.noise_scale = state["noise_scale"]
        self.noise_correlation = state["noise_correlation"]
        noise_state = state["noise_state"]
        self._noise_state = None if noise_state is None else noise_state.to(self.device)
        self.bc_alpha = state["bc_alpha"]
        self.bc_mask = state["bc_mask"]
        self.set_learn_mask(list(state["learn_mask"]))
        anchor = state["bc_anchor"]
        self.bc_anchor = None
        if anchor is not None:
            self.set_bc_anchor(True)  # the actor's structure; its weights from the checkpoint
            self.bc_anchor.load_state_dict(anchor)
        average = state["actor_average"]
        self.start_actor_average(None)
        if average is not None:
            self.start_actor_average(1)  # the actor's structure; weights and rate as saved
            self.actor_average.load_state_dict(average)
            self.average_rate = float(state["average_rate"])
            self.average_judged = bool(state["average_judged"])
