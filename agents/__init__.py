"""CoTDiffusion: a visual planner that draws the next subgoal image, and its low-level heads.

Modules (import them directly; this package imports nothing on its own):

- `agents.config`: typed, validated configs of every model part, JSON round-trip, presets;
- `agents.tokenizer`: the offline prompt tokenizer, built from the training data's prompts;
- `agents.objects`: object crops and boxes from segmentation (the simulator is the detector);
- `agents.layers`: attention blocks shared by the models;
- `agents.encoder`: the multimodal prompt encoder (T5 + object tokens) and observation tokens;
- `agents.alignment`: the semantic alignment module, its mask decoder and the done/progress head;
- `agents.planner`: the pixel-space CFG visual planner; `agents.samplers`: the registry of its
  samplers (DDIM, DPM++), whose settings checkpoints keep; `agents.sampling`: the sampling loop;
- `agents.low_level`, `agents.normalizer`, `agents.ema`: the low-level heads (gcbc, dp), the action
  normaliser fitted from data, the EMA of the planner's weights;
- `agents.policy`: `CoTDiffusionPolicy`, all of it in one object: the stages' losses, the closed loop
  (`reset`, `act`), `save_pretrained` / `from_pretrained`;
- `agents.methods`: the registry of what `agents.train` trains and evaluation loads (`cotd`);
- `agents.runs`: run directories (runs/<method>-<time>), the latest run, a run's data.json;
- `agents.registry`: the name -> entry table the registries are made of;
- `agents.train`: the trainer (`python -m agents.train`), on CPU or under `accelerate launch`.

`agents.config.CoTDiffusionConfig` is the one config of the whole model (presets, dotted overrides).

`agents/` never imports `tasks/`: env and agent meet in `eval/`.
"""
