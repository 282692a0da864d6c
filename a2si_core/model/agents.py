"""Iterative Agents Selection (IAS) with the Tri-Stage Agents Optimization strategy.

A pool of learnable queries ``Q_l`` (``pool_size`` x C; ``num_agents`` for ``fixed``) attends to
the image patch and superpoint features through ``num_layers`` attention layers (paper n = 3):
each layer is cross-attention to the image, cross-attention to the cloud and an FFN (post-LN).
The result is ``Q_A``. A query evaluation block scores every query:
``S_q = s_q + w^T LN(Q_A_q)``, a learnable per-query score plus a linear read-out of the
aggregated query, so the score is both a property of the query and of the scene it just read.
The read-out sees ``Q_A`` detached: scores are trained by the selection signals only, and the
REINFORCE loss never reaches the backbones (the paper: "used to update the query scores").

Selection (``cfg.selection``):
- ``fixed`` (M3/M6): ``num_agents`` learnable queries, no pool, all used.
- ``topk`` (M4/M7): the ``num_agents`` best by ``S_q`` in training and inference.
- ``tri_stage`` (M5/M8), driven by ``set_stage`` and the module's train/eval mode:
  Stage I (warm-up): top-k, as ``topk``.
  Stage II (training only): ``a ~ Bernoulli(sigmoid(S_q))`` for every pool query; all queries
  take part with the soft mask ``beta + (1 - beta) a``; ``reinforce_loss`` trains ``S_q``.
  Stage III (any eval-mode forward): deterministic top-k by ``S_q``.

The agents' soft weights enter the interaction as a log-weight bias on the write-back softmax
(see interaction.py). For hard top-k selections the bias is ``log p - stopgrad(log p)``: zero
in value, so the forward pass is a plain top-k, but its gradient lets the task loss raise the
scores of agents whose contribution helped (without it Stage I would never train ``S_q``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import AgentConfig
from a2si_core.model.interaction import FeedForward, MultiHeadAttention

STAGE_WARMUP, STAGE_REINFORCE, STAGE_OPTIMAL = 1, 2, 3


@dataclass
class AgentOutputs:
    """What the selection did for one forward pass. Q = pool size (``num_agents`` if fixed).

    scores: (Q,) S_q (logits). probs: (Q,) sigmoid(S_q). actions: (Q,) float 0/1: the
    Bernoulli draw in Stage II, the selection indicator otherwise. log_probs: (Q,)
    log P(a) = a log p + (1 - a) log(1 - p). entropies: (Q,) Bernoulli entropy of p.
    local_rewards: (Q,) 1/2 [cos(F_q, F_i) + cos(F_q, F_p)], detached. weights: (Q,) the
    weight each query had in the interaction (soft mask in Stage II, 1/0 otherwise).
    selected: (k',) long indices of the queries used as agents (k' = num_agents except
    Stage II). stage: 1, 2 or 3 (0 for ``fixed``: no policy, scores are zeros).
    """
    scores: torch.Tensor
    probs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    entropies: torch.Tensor
    local_rewards: torch.Tensor
    weights: torch.Tensor
    selected: torch.Tensor
    stage: int


class QueryAggregationLayer(nn.Module):
    """Queries read the image, then the cloud, then an FFN; post-LN."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.img_attention = MultiHeadAttention(d_model, num_heads, dropout)
        self.pcd_attention = MultiHeadAttention(d_model, num_heads, dropout)
        self.ffn = FeedForward(d_model, ffn_dim, dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(d_model) for _ in range(3))

    def forward(self, queries: torch.Tensor, img_feats: torch.Tensor,
                pcd_feats: torch.Tensor) -> torch.Tensor:
        """queries (Q, C), img_feats (M, C), pcd_feats (N, C) -> (Q, C)."""
        queries = self.norms[0](queries + self.img_attention(queries, img_feats))
        queries = self.norms[1](queries + self.pcd_attention(queries, pcd_feats))
        return self.norms[2](queries + self.ffn(queries))


class IterativeAgentsSelection(nn.Module):
    """Query pool, aggregation layers, query evaluation block and the selection policy."""

    def __init__(self, cfg: AgentConfig, d_model: int, num_heads: int, ffn_dim: int,
                 dropout: float = 0.0):
        super().__init__()
        if cfg.selection not in ("fixed", "topk", "tri_stage"):
            raise ValueError(f"unknown agent selection '{cfg.selection}'")
        pool = cfg.num_agents if cfg.selection == "fixed" else cfg.pool_size
        if not 0 < cfg.num_agents <= pool:
            raise ValueError(f"num_agents={cfg.num_agents} must be in 1..pool_size={pool}")
        if not 0.0 < cfg.soft_mask_beta <= 1.0:
            raise ValueError(f"soft_mask_beta={cfg.soft_mask_beta} must be in (0, 1]")
        self.cfg = cfg
        # Unit-variance init keeps the queries distinct from the first step; small ones would
        # all read the same uniform average and start identical.
        self.queries = nn.Parameter(torch.randn(pool, d_model))
        self.layers = nn.ModuleList(QueryAggregationLayer(d_model, num_heads, ffn_dim, dropout)
                                    for _ in range(cfg.num_layers))
        # ``fixed`` has no policy: no scores to learn (and no parameters DDP would see unused).
        self.scored = cfg.selection != "fixed"
        if self.scored:
            self.score_bias = nn.Parameter(torch.zeros(pool))
            self.score_head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, 1))
        self.stage = STAGE_WARMUP

    @property
    def pool_size(self) -> int:
        """Number of learned queries the k agents are selected from."""
        return self.queries.shape[0]

    def set_stage(self, stage: int) -> None:
        """1: warm-up (top-k), 2: rewards-guided (Bernoulli, training), 3: optimal (top-k)."""
        if stage not in (STAGE_WARMUP, STAGE_REINFORCE, STAGE_OPTIMAL):
            raise ValueError(f"agent stage must be 1, 2 or 3, got {stage}")
        self.stage = stage

    def effective_stage(self) -> int:
        """The stage this forward pass runs: 0 for ``fixed`` (no policy); for ``topk`` warm-up in
        training, optimal in eval; for ``tri_stage`` the ``set_stage`` stage in training, optimal
        in eval."""
        if self.cfg.selection == "fixed":
            return 0
        if self.cfg.selection == "topk":
            return STAGE_WARMUP if self.training else STAGE_OPTIMAL
        if not self.training:
            return STAGE_OPTIMAL
        return self.stage

    def forward(self, img_feats: torch.Tensor, pcd_feats: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, AgentOutputs]:
        """Aggregate the query pool and select the agents.

        Args:
            img_feats: (M, C) image patch features (with positional encoding).
            pcd_feats: (N, C) superpoint features (with positional encoding).

        Returns:
            agents: (k', C) the selected aggregated queries A.
            agent_bias: (k',) log-weight of each agent for the interaction's write-back.
            outputs: AgentOutputs over the whole pool.
        """
        queries = self.queries                                        # (Q, C)
        for layer in self.layers:
            queries = layer(queries, img_feats, pcd_feats)            # (Q, C)

        if self.scored:
            scores = self.score_bias + self.score_head(queries.detach()).squeeze(-1)   # (Q,)
        else:
            scores = queries.new_zeros(self.pool_size)
        probs = torch.sigmoid(scores)
        log_p, log_not_p = F.logsigmoid(scores), F.logsigmoid(-scores)
        entropies = -(probs * log_p + (1.0 - probs) * log_not_p)
        with torch.no_grad():
            q = F.normalize(queries, dim=-1)
            img_mean = F.normalize(img_feats, dim=-1).mean(dim=0)    # mean cosine = cos to mean
            pcd_mean = F.normalize(pcd_feats, dim=-1).mean(dim=0)
            local_rewards = 0.5 * (q @ img_mean + q @ pcd_mean)       # (Q,)

        stage = self.effective_stage()
        if stage == 0:
            selected = torch.arange(self.pool_size, device=scores.device)
            actions = torch.ones_like(scores)
            agent_bias = torch.zeros_like(scores)
            weights = torch.ones_like(scores)
        elif stage == STAGE_REINFORCE:
            actions = torch.bernoulli(probs.detach())
            weights = self.cfg.soft_mask_beta + (1.0 - self.cfg.soft_mask_beta) * actions
            selected = torch.arange(self.pool_size, device=scores.device)
            agent_bias = torch.log(weights)
        else:
            selected = torch.topk(scores.detach(), self.cfg.num_agents).indices
            actions = torch.zeros_like(scores).index_fill_(0, selected, 1.0)
            weights = actions
            agent_bias = log_p[selected] - log_p[selected].detach()

        log_probs = actions * log_p + (1.0 - actions) * log_not_p
        out = AgentOutputs(scores=scores, probs=probs, actions=actions, log_probs=log_probs,
                           entropies=entropies, local_rewards=local_rewards, weights=weights,
                           selected=selected, stage=stage)
        return queries[selected], agent_bias, out


@dataclass
class StageInfo:
    """What ``TriStageSchedule`` gives for one epoch: the stage and that epoch's alpha and tau."""
    stage: int      # 1 (warm-up) or 2 (rewards-guided)
    alpha: float    # local/global reward mix
    tau: float      # time constant of alpha at this epoch


class TriStageSchedule:
    """Epoch -> stage, alpha, tau. Epochs count from 0.

    Epochs ``0 .. warmup_epochs-1`` are Stage I; afterwards epoch e is Stage II when
    ``(e - warmup_epochs) % stage2_every == 0`` (so the first epoch after the warm-up, then every
    ``stage2_every``-th: 15, 20, 25, ... with the paper's numbers), Stage I otherwise.
    ``tau(e) = max(tau_min, tau_init * tau_decay ** (e // tau_decay_every))`` and
    ``alpha(e) = 1 - exp(-e / tau(e))``. Stage III is inference (eval mode), not an epoch.
    """

    def __init__(self, cfg: AgentConfig):
        if cfg.stage2_every < 1 or cfg.warmup_epochs < 0 or cfg.tau_decay_every < 1:
            raise ValueError("stage2_every and tau_decay_every must be >= 1, warmup_epochs >= 0")
        self.cfg = cfg

    def stage(self, epoch: int) -> int:
        """Stage of ``epoch``: II (rewards-guided) on the epochs the class docstring names, I
        otherwise, and always I unless the selection is ``tri_stage``."""
        if epoch < self.cfg.warmup_epochs or self.cfg.selection != "tri_stage":
            return STAGE_WARMUP
        return (STAGE_REINFORCE if (epoch - self.cfg.warmup_epochs) % self.cfg.stage2_every == 0
                else STAGE_WARMUP)

    def tau(self, epoch: int) -> float:
        """``max(tau_min, tau_init * tau_decay ** (epoch // tau_decay_every))``."""
        c = self.cfg
        return max(c.tau_min, c.tau_init * c.tau_decay ** (epoch // c.tau_decay_every))

    def alpha(self, epoch: int) -> float:
        """Local/global reward mix of ``epoch``: ``1 - exp(-epoch / tau(epoch))`` (0 at epoch 0)."""
        return 1.0 - math.exp(-epoch / self.tau(epoch))

    def __call__(self, epoch: int) -> StageInfo:
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        return StageInfo(stage=self.stage(epoch), alpha=self.alpha(epoch), tau=self.tau(epoch))


def reinforce_loss(agent_outputs: AgentOutputs, task_loss: torch.Tensor, alpha: float,
                   cfg: AgentConfig) -> torch.Tensor:
    """Stage II loss ``L_full = L_g - mu * sum(Entropy)``; zero outside Stage II.

    ``L_rl`` is the (detached) task loss of this forward pass and ``1 / L_rl`` its global
    reward. The global reward is the outcome of the joint draw, so it is credited to the queries
    that were drawn (``a = 1``): per query ``reward = alpha * local + (1 - alpha) * a / L_rl``.
    Credited to every query alike it would cancel exactly against the mean baseline. Then
    ``L_g = -sum_q (reward_q - mean(reward)) * log P(a_q)``, the mean taken over the pool.

    Args:
        agent_outputs: from the forward pass whose ``task_loss`` is given.
        task_loss: scalar tensor (its value only is used).
        alpha: the schedule's alpha for this epoch.
        cfg: AgentConfig (``entropy_weight`` = mu).

    Returns:
        scalar tensor; gradients reach the query scores only.
    """
    out = agent_outputs
    if out.stage != STAGE_REINFORCE:
        return out.scores.new_zeros(())
    l_rl = task_loss.detach().to(out.scores.dtype).clamp_min(torch.finfo(out.scores.dtype).eps)
    rewards = alpha * out.local_rewards + (1.0 - alpha) * out.actions / l_rl      # (Q,)
    advantage = (rewards - rewards.mean()).detach()
    loss_g = -(advantage * out.log_probs).sum()
    return loss_g - cfg.entropy_weight * out.entropies.sum()
