"""Small helpers several test modules share (importable: pytest puts tests/ on sys.path)."""

from __future__ import annotations


def first_seed_where(env, pred, start: int = 0, tries: int = 80) -> int:
    """The first seed from `start` whose episode satisfies pred(base env); the env is left
    reset to it."""
    for seed in range(start, start + tries):
        env.reset(seed=seed)
        if pred(env.unwrapped):
            return seed
    raise AssertionError(f"no episode in seeds {start}..{start + tries - 1} satisfies the condition")
