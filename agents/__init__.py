"""CoTDiffusion: a visual planner that draws the next subgoal image, and its low-level heads.

Modules (import them directly; this package imports nothing on its own):

- `agents.config`: typed, validated configs of every model part, JSON round-trip, presets;
- `agents.tokenizer`: the offline prompt tokenizer built from the task packs' prompt words;
- `agents.objects`: object crops and boxes from segmentation (the simulator is the detector);
- `agents.layers`: attention blocks shared by the models;
- `agents.encoder`: the multimodal prompt encoder (T5 + object tokens) and observation tokens;
- `agents.alignment`: the semantic alignment module, its mask decoder and the done/progress head;
- `agents.planner`, `agents.samplers`: the pixel-space CFG visual planner and its DDIM / DPM++ loops;
- `agents.low_level`, `agents.normalizer`, `agents.ema`: the low-level heads (gcbc, dp), the action
  normaliser fitted from data, the EMA of the planner's weights;
- `agents.policy`: `CoTDiffusionPolicy`, all of it in one object: the stages' losses, the closed loop
  (`reset`, `act`), `save_pretrained` / `from_pretrained`;
- `agents.train`: the trainer (`python -m agents.train`), on CPU or under `accelerate launch`.

`agents.config.CoTDiffusionConfig` is the one config of the whole model (presets, dotted overrides).

`agents/` never imports `tasks/`: env and agent meet in `eval/`.
"""
