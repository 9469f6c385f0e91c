"""CoTDiffusion: a visual planner that draws the next subgoal image, and its low-level heads.

Modules (import them directly; this package imports nothing on its own):

- `agents.config`: typed, validated configs of every model part, JSON round-trip, presets;
- `agents.tokenizer`: the offline prompt tokenizer built from the task packs' prompt words;
- `agents.objects`: object crops and boxes from segmentation (the simulator is the detector);
- `agents.layers`: attention blocks shared by the models;
- `agents.encoder`: the multimodal prompt encoder (T5 + object tokens) and observation tokens;
- `agents.alignment`: the semantic alignment module, its mask decoder and the done/progress head.

`agents/` never imports `tasks/`: env and agent meet in `eval/`.
"""
