"""Coarse cross-modal interaction: Reliable Agents Interaction (A2SI) and the baseline transformer.

Both modules take one image's patch features ``img_feats`` (M, C) and one cloud's superpoint
features ``pcd_feats`` (N, C) (positional encodings already added) and return refined
features of the same shapes. Batch size is one pair, as in the baseline (clouds differ in size).

``BaselineTransformer`` (variants M1/M2) is 2D3D-MATR's interaction: ``num_blocks`` blocks of
[self, cross] attention, ``num_heads`` heads, FFN, post-LayerNorm, one set of weights shared
by both modalities. Its cost is O(M^2 + N^2 + MN) per block.

``ReliableAgentsInteraction`` (variants M3-M8) is the paper's RAI (eqs. 13-15). The k selected
agents A (k, C) are the queries; image and point features are keys and values, each modality
with one projection used for both key and value as eq. 13-14 write it
(``K_i = V_i = W^I F_i``, ``K_p = V_p = W^P F_p``). Per block and per head:

    Q   = W^Q A                               (k, d)
    L_i = Q K_i^T / sqrt(d)                   (k, M)   image-agent logits
    L_p = Q K_p^T / sqrt(d)                   (k, N)   point-agent logits
    G_i = softmax_M(L_i) V_i                  (k, d)   image summarised by the agents (eq. 15)
    G_p = softmax_N(L_p) V_p                  (k, d)   cloud summarised by the agents

Write-back (the step the paper leaves implicit). We use the standard agent-attention form
(Han et al., "Agent Attention", ECCV 2024: ``O = softmax(Q_tok A^T) softmax(A K^T) V``): every
token reads the agents' summaries through its own attention over the k agents, with the token's
key as its query, i.e. the same logits transposed and normalised over the agents:

    W_i = softmax_k(L_i^T + b)                (M, k)   b = log agent weight (soft mask)
    img message = W^O_img [W_i G_i ; W_i G_p] (M, C)   self (image) and cross (cloud) paths
    pcd message = W^O_pcd [W_p G_p ; W_p G_i] (N, C)

followed by residual + LayerNorm, FFN + LayerNorm (post-LN, as the baseline). The agents are
refined between blocks with what they gathered, ``A <- LN(A + W^A [G_i ; G_p])``, so later
blocks see agents that already carry both modalities. Reusing the key as the token query keeps
the paper's three projections (no extra W per token) and makes one logits matrix serve both
directions. ``b`` turns the Stage II soft mask ``beta + (1 - beta) a`` into a multiplicative
weight of each agent's contribution (softmax(L + log w) is proportional to w * exp(L)). Cost is
O((M + N) k) per block: linear in the number of patches, where the baseline is quadratic.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import InteractionConfig


def _split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(L, C) -> (h, L, C/h)."""
    length, channels = x.shape
    return x.view(length, num_heads, channels // num_heads).transpose(0, 1)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(h, L, d) -> (L, h*d)."""
    heads, length, dim = x.shape
    return x.transpose(0, 1).reshape(length, heads * dim)


class FeedForward(nn.Module):
    """The transformer feed-forward block: Linear -> ReLU -> Dropout -> Linear, (L, C) -> (L, C)."""
    def __init__(self, d_model: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(inplace=True),
                                 nn.Dropout(dropout), nn.Linear(ffn_dim, d_model))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (L, C) -> (L, C)."""
        return self.net(x)


class MultiHeadAttention(nn.Module):
    """Multi-head attention of (L, C) queries over (S, C) memory, optional additive key bias."""

    def __init__(self, d_model: int, num_heads: int, dropout: float):
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.dropout = dropout
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, memory: torch.Tensor,
                key_bias: torch.Tensor | None = None) -> torch.Tensor:
        """x (L, C), memory (S, C), key_bias (S,) added to every query's logits -> (L, C)."""
        q = _split_heads(self.q_proj(x), self.num_heads)          # (h, L, d)
        k = _split_heads(self.k_proj(memory), self.num_heads)     # (h, S, d)
        v = _split_heads(self.v_proj(memory), self.num_heads)     # (h, S, d)
        mask = None if key_bias is None else key_bias.to(q.dtype).view(1, 1, -1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(_merge_heads(out))                   # (L, C)


class AttentionLayer(nn.Module):
    """Post-LN transformer layer: x = LN(x + MHA(x, memory)); x = LN(x + FFN(x))."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.ffn = FeedForward(d_model, ffn_dim, dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor,
                key_bias: torch.Tensor | None = None) -> torch.Tensor:
        """x (L, C), memory (S, C) -> (L, C)."""
        x = self.norm1(x + self.drop(self.attention(x, memory, key_bias)))
        return self.norm2(x + self.drop(self.ffn(x)))


class BaselineTransformer(nn.Module):
    """2D3D-MATR interaction: [self, cross] x num_blocks, weights shared by both modalities."""

    def __init__(self, cfg: InteractionConfig):
        super().__init__()
        args = (cfg.d_model, cfg.num_heads, cfg.ffn_dim, cfg.dropout)
        self.self_layers = nn.ModuleList(AttentionLayer(*args) for _ in range(cfg.num_blocks))
        self.cross_layers = nn.ModuleList(AttentionLayer(*args) for _ in range(cfg.num_blocks))

    def forward(self, img_feats: torch.Tensor, pcd_feats: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine both modalities.

        Args:
            img_feats: (M, C) image patch features.
            pcd_feats: (N, C) superpoint features.

        Returns:
            img_feats: (M, C), pcd_feats: (N, C).
        """
        for self_layer, cross_layer in zip(self.self_layers, self.cross_layers):
            img_feats = self_layer(img_feats, img_feats)
            pcd_feats = self_layer(pcd_feats, pcd_feats)
            # Sequential cross update (GeoTransformer / 2D3D-MATR order): the cloud reads the
            # image features this block already refined.
            img_feats = cross_layer(img_feats, pcd_feats)
            pcd_feats = cross_layer(pcd_feats, img_feats)
        return img_feats, pcd_feats


class AgentInteractionBlock(nn.Module):
    """One RAI block (see the module docstring for the equations)."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.scale = 1.0 / math.sqrt(d_model // num_heads)
        self.agent_proj = nn.Linear(d_model, d_model)   # W^Q
        self.img_proj = nn.Linear(d_model, d_model)     # W^I (key = value, eq. 14)
        self.pcd_proj = nn.Linear(d_model, d_model)     # W^P (key = value, eq. 13)
        self.img_message = nn.Linear(2 * d_model, d_model)
        self.pcd_message = nn.Linear(2 * d_model, d_model)
        self.agent_update = nn.Linear(2 * d_model, d_model)
        self.img_norm1, self.img_norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.pcd_norm1, self.pcd_norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.agent_norm = nn.LayerNorm(d_model)
        self.img_ffn = FeedForward(d_model, ffn_dim, dropout)
        self.pcd_ffn = FeedForward(d_model, ffn_dim, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, img_feats: torch.Tensor, pcd_feats: torch.Tensor, agents: torch.Tensor,
                agent_bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """img_feats (M, C), pcd_feats (N, C), agents (k, C), agent_bias (k,) -> same shapes."""
        h = self.num_heads
        q = _split_heads(self.agent_proj(agents), h)               # (h, k, d)
        kv_i = _split_heads(self.img_proj(img_feats), h)           # (h, M, d)
        kv_p = _split_heads(self.pcd_proj(pcd_feats), h)           # (h, N, d)
        logits_i = torch.matmul(q, kv_i.transpose(1, 2)) * self.scale   # (h, k, M)
        logits_p = torch.matmul(q, kv_p.transpose(1, 2)) * self.scale   # (h, k, N)
        gather_i = torch.matmul(logits_i.softmax(dim=-1), kv_i)   # (h, k, d)
        gather_p = torch.matmul(logits_p.softmax(dim=-1), kv_p)   # (h, k, d)

        bias = agent_bias.to(logits_i.dtype).view(1, 1, -1)
        read_i = (logits_i.transpose(1, 2) + bias).softmax(dim=-1)      # (h, M, k)
        read_p = (logits_p.transpose(1, 2) + bias).softmax(dim=-1)      # (h, N, k)
        img_msg = torch.cat([_merge_heads(torch.matmul(read_i, gather_i)),
                             _merge_heads(torch.matmul(read_i, gather_p))], dim=-1)  # (M, 2C)
        pcd_msg = torch.cat([_merge_heads(torch.matmul(read_p, gather_p)),
                             _merge_heads(torch.matmul(read_p, gather_i))], dim=-1)  # (N, 2C)

        img_feats = self.img_norm1(img_feats + self.drop(self.img_message(img_msg)))
        img_feats = self.img_norm2(img_feats + self.drop(self.img_ffn(img_feats)))
        pcd_feats = self.pcd_norm1(pcd_feats + self.drop(self.pcd_message(pcd_msg)))
        pcd_feats = self.pcd_norm2(pcd_feats + self.drop(self.pcd_ffn(pcd_feats)))
        gathered = torch.cat([_merge_heads(gather_i), _merge_heads(gather_p)], dim=-1)  # (k, 2C)
        agents = self.agent_norm(agents + self.agent_update(gathered))
        return img_feats, pcd_feats, agents


class ReliableAgentsInteraction(nn.Module):
    """RAI: ``num_blocks`` agent-attention blocks, agents as the only path between tokens."""

    def __init__(self, cfg: InteractionConfig):
        super().__init__()
        self.blocks = nn.ModuleList(
            AgentInteractionBlock(cfg.d_model, cfg.num_heads, cfg.ffn_dim, cfg.dropout)
            for _ in range(cfg.num_blocks))

    def forward(self, img_feats: torch.Tensor, pcd_feats: torch.Tensor, agents: torch.Tensor,
                agent_bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine both modalities through the agents.

        Args:
            img_feats: (M, C) image patch features.
            pcd_feats: (N, C) superpoint features.
            agents: (k, C) the selected agents A.
            agent_bias: (k,) log-weight of each agent in the write-back (0 = full weight);
                None for all zeros.

        Returns:
            img_feats: (M, C), pcd_feats: (N, C).
        """
        if agent_bias is None:
            agent_bias = agents.new_zeros(agents.shape[0])
        for block in self.blocks:
            img_feats, pcd_feats, agents = block(img_feats, pcd_feats, agents, agent_bias)
        return img_feats, pcd_feats
