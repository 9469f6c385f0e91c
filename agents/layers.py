"""Attention blocks and token-sequence helpers shared by the models (pre-norm transformers).

Masks follow `torch.nn.functional.scaled_dot_product_attention`: a boolean mask is True where
attention is allowed. Token masks are (B, N) booleans, True for real tokens.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def mlp(dims: list[int], act: type[nn.Module] = nn.GELU) -> nn.Sequential:
    """Linear layers through `dims` with `act` between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        if i:
            layers.append(act())
        layers.append(nn.Linear(a, b))
    return nn.Sequential(*layers)


def attention_mask(q_len: int, key_mask: torch.Tensor | None, causal: bool) -> torch.Tensor | None:
    """(B, 1, Q, K) boolean mask from the keys' padding mask (B, K) and causality. A query may
    always attend to its own position (when Q == K), so no row is empty even for padding."""
    if key_mask is None and not causal:
        return None
    k_len = key_mask.shape[1] if key_mask is not None else q_len
    device = key_mask.device if key_mask is not None else None
    allowed = torch.ones(q_len, k_len, dtype=torch.bool, device=device)
    if causal:
        allowed = torch.tril(allowed)
    allowed = allowed[None, None]
    if key_mask is not None:
        allowed = allowed & key_mask[:, None, None, :]
        if q_len == k_len:
            allowed = allowed | torch.eye(q_len, dtype=torch.bool, device=device)
    return allowed


class Attention(nn.Module):
    """Multi-head attention of queries `x` over keys/values `context` (default: `x`)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, mask: torch.Tensor | None = None):
        context = x if context is None else context
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, mlp_ratio: float, dropout: float):
        hidden = int(dim * mlp_ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))


class SelfAttentionBlock(nn.Module):
    """x + attn(ln(x)) then x + mlp(ln(x)); causal or not, with the tokens' padding mask."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, causal: bool = False):
        super().__init__()
        self.causal = causal
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.ff = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask=attention_mask(x.shape[1], mask, self.causal))
        return x + self.ff(self.norm2(x))


class CrossAttentionBlock(nn.Module):
    """A decoder block: self-attention over the queries (causal if asked), cross-attention from
    the queries to `context` (with its padding mask), then the MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, causal: bool = False):
        super().__init__()
        self.causal = causal
        self.norm1, self.norm2, self.norm3, self.norm_ctx = (nn.LayerNorm(dim) for _ in range(4))
        self.self_attn = Attention(dim, heads, dropout)
        self.cross_attn = Attention(dim, heads, dropout)
        self.ff = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor, x_mask: torch.Tensor | None = None,
                context_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.self_attn(self.norm1(x), mask=attention_mask(x.shape[1], x_mask, self.causal))
        cross_mask = None if context_mask is None else context_mask[:, None, None, :]
        x = x + self.cross_attn(self.norm2(x), self.norm_ctx(context), mask=cross_mask)
        return x + self.ff(self.norm3(x))


def pack(tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move each row's real tokens to the front, in order (padding after them), and cut the
    columns that are padding in every row (keeping at least one).
    (B, N, D), (B, N) -> (B, N', D), (B, N')."""
    order = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices
    tokens = torch.gather(tokens, 1, order[..., None].expand_as(tokens))
    mask = torch.gather(mask, 1, order)
    n = max(int(mask.sum(1).max().item()) if mask.numel() else 0, 1)
    return tokens[:, :n], mask[:, :n]


def concat_packed(a: torch.Tensor, a_mask: torch.Tensor, b: torch.Tensor, b_mask: torch.Tensor):
    """[a's real tokens, b's real tokens, padding] per row: (B, N', D), (B, N')."""
    return pack(torch.cat([a, b], dim=1), torch.cat([a_mask, b_mask], dim=1))


def last_token(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The last real token of each row of a packed sequence (the first token if none): (B, D)."""
    idx = (mask.sum(1) - 1).clamp(min=0)
    return tokens[torch.arange(tokens.shape[0], device=tokens.device), idx]
