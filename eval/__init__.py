"""Evaluation: where the task packs (`tasks/`) and the agents (`agents/`) meet.

- `eval.runner`: the closed loop (env <-> policy), one JSON line per episode, parallel workers;
- `eval.policies`: the policies it runs (CoTDiffusion, oracle subgoals + a low-level head, random);
- `eval.benchmark`: success per task x level; `eval.horizon_sweep`: success vs horizon;
- `eval.subgoal_quality`: generated subgoals vs the oracle's keyframes, sampler latency.
"""
