"""CoTDiffusion's prompt encoder, observation tokens, semantic alignment module and its heads
(`agents.config`, `agents.tokenizer`, `agents.objects`, `agents.encoder`, `agents.alignment`),
at the `cpu-tiny` preset on synthetic images; no network."""

from __future__ import annotations

import socket
import string

import pytest
import torch

from agents.alignment import AlignmentModel, MaskDecoder, ProgressHead, SemanticAlignment
from agents.config import (PART_CONFIGS, PRESETS, AlignmentConfig, MaskDecoderConfig, ObjectEncoderConfig,
                           PromptEncoderConfig, preset_config, preset_configs)
from agents.encoder import MultimodalEncoder, ObjectEncoder, PromptEncoder
from agents.objects import DUMMY_BOX, find_objects
from agents.tokenizer import build_prompt_tokenizer, corpus_lines

V, H = 2, 32  # views (front, top), image size of the cpu-tiny mask decoder


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    """Any connection attempt fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")
    monkeypatch.setattr(socket.socket, "connect", refuse)


def scene(object_counts, seed=0, extra_ids=()):
    """Images (B, V, 3, H, W) uint8 and segmentations (B, V, H, W): object i of a sample is a
    5x5 square of id 10 + i and a colour of its own, placed at random; `extra_ids` paint
    background stripes (as the table / mat ids of the real renders)."""
    g = torch.Generator().manual_seed(seed)
    b = len(object_counts)
    rgb = torch.zeros(b, V, 3, H, H, dtype=torch.uint8)
    seg = torch.zeros(b, V, H, H, dtype=torch.long)
    for j, i in enumerate(extra_ids):
        seg[:, :, j:: len(extra_ids) + 1, :] = i
    for s, n in enumerate(object_counts):
        for v in range(V):
            for i in range(n):
                y, x = (torch.randint(0, H - 5, (2,), generator=g)).tolist()
                seg[s, v, y: y + 5, x: x + 5] = 10 + i
                rgb[s, v, :, y: y + 5, x: x + 5] = torch.tensor([40 + 50 * i, 200 - 30 * i, 25 * (i + 1)],
                                                                dtype=torch.uint8)[:, None, None]
    return rgb, seg


def prompt(text_before="Rearrange objects to this setup", text_after="and then restore.", n=2, seed=7):
    rgb, seg = scene([n], seed)
    return {"segments": [("text", text_before + " "), ("image", "scene"), ("text", " " + text_after)],
            "assets": {"scene": {"rgb": rgb[0], "segmentation": seg[0], "kind": "scene"}}}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return AlignmentModel(preset_configs("cpu-tiny")).eval()


# ------------------------------------------------------------------------------ configs
@pytest.mark.parametrize("cls, field, value", [
    (ObjectEncoderConfig, "crop_size", 0),
    (ObjectEncoderConfig, "crop_size", 20),  # not a multiple of patch_size 16
    (ObjectEncoderConfig, "num_views", True),  # a bool is no int
    (ObjectEncoderConfig, "bbox_fourier_bands", -1),
    (PromptEncoderConfig, "dropout", 1.5),
    (PromptEncoderConfig, "text_encoder_path", 3),
    (AlignmentConfig, "fusion_heads", 7),  # 768 not divisible by 7
    (AlignmentConfig, "max_tokens", -1),
    (MaskDecoderConfig, "image_size", 96),  # not 4 * a power of 2
])
def test_config_rejects_bad_values_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


def test_config_json_round_trip_and_unknown_keys(tmp_path):
    for preset in PRESETS:
        for part, cfg in preset_configs(preset).items():
            assert type(cfg).from_json(cfg.to_json()) == cfg
            cfg.save(tmp_path / f"{part}.json")
            assert type(cfg).load(tmp_path / f"{part}.json") == cfg
    with pytest.raises(ValueError, match="unknown keys.*'vit_depth'"):
        ObjectEncoderConfig.from_dict({"vit_depth": 3, "embed_dim": 32})
    with pytest.raises(ValueError, match="embed_dim differs"):
        preset_configs("cpu-tiny", {"alignment": {"embed_dim": 64}})
    paper = preset_configs("paper")
    assert set(paper) == set(PART_CONFIGS)
    assert (paper["object_encoder"].vit_layers, paper["object_encoder"].vit_heads) == (4, 24)
    assert {c.embed_dim for c in paper.values() if hasattr(c, "embed_dim")} == {768}
    assert not paper["grounding"].enabled  # the paper's method has no grounding module


# ------------------------------------------------------------------------------ tokenizer
def test_offline_tokenizer_covers_task_words_and_round_trips():
    from tasks.pick_in_order_then_restore import prompt_template
    from tasks.rearrange_then_restore import PROMPT_TEMPLATE, ROTATE_TEMPLATE, STACK_TEMPLATE
    from tasks.sweep_without_exceeding import PROMPT_TEMPLATE as SWEEP, PROMPT_TEMPLATE_L3 as SWEEP_L3, QUANTIFIERS

    tok = build_prompt_tokenizer(corpus_lines(), preset_config("cpu-tiny", "prompt_encoder").max_vocab_size)
    templates = [PROMPT_TEMPLATE, ROTATE_TEMPLATE, STACK_TEMPLATE, SWEEP, SWEEP_L3]
    templates += [prompt_template(k, l3) for k in range(1, 6) for l3 in (False, True)]
    words = {w for t in templates for lit, *_ in string.Formatter().parse(t) for w in lit.replace(".", " ")
             .replace(",", " ").split()} | set(QUANTIFIERS)
    for w in sorted(words):
        ids = tok(w, add_special_tokens=False)["input_ids"]
        assert len(ids) == 1 and ids[0] != tok.unk_token_id, (w, tok.convert_ids_to_tokens(ids))
    fill = lambda t: t.format(**{**{n: "{" + n + "}" for _, n, _, _ in string.Formatter().parse(t) if n},  # noqa: E731
                                 "quantifier": "two", "angle": "135"})
    texts = [fill(t) for t in templates]
    for text in texts + ["then line them up against", "rotate it 270 degrees."]:
        ids = tok(text, add_special_tokens=False)["input_ids"]
        assert tok.unk_token_id not in ids
        assert tok.decode(ids) == text
    assert (tok.pad_token_id, tok.eos_token_id, tok.unk_token_id) == (0, 1, 2)


# ------------------------------------------------------------------------------ objects
def test_crops_found_for_every_segmentation_id():
    rgb, seg = scene([4], seed=3, extra_ids=(16, 17))
    objs = find_objects(rgb[0], seg[0], crop_size=16, object_ids=[10, 11, 12, 13])
    assert objs.crops.shape == (2 * 4, 3, 16, 16)
    assert objs.views.tolist() == [0] * 4 + [1] * 4 and objs.ids.tolist() == [10, 11, 12, 13] * 2
    assert torch.allclose(objs.boxes[:, 2:], torch.full((8, 2), 5 / H))  # 5x5 px squares
    for k in range(len(objs)):  # the crop's centre is its object's colour
        v, i = int(objs.views[k]), int(objs.ids[k])
        ys, xs = torch.nonzero(seg[0, v] == i, as_tuple=True)
        colour = rgb[0, v, :, ys[0], xs[0]].float() / 255
        assert torch.allclose(objs.crops[k, :, 8, 8], colour, atol=1e-3)
        assert torch.allclose(objs.boxes[k, :2], torch.tensor([xs.float().mean() + 0.5, ys.float().mean() + 0.5]) / H)
    # every nonzero id without object_ids (the stripes too); dummy boxes for object images
    assert set(find_objects(rgb[0], seg[0], 16).ids.tolist()) == {10, 11, 12, 13, 16, 17}
    assert (find_objects(rgb[0], seg[0], 16, [10], dummy_box=True).boxes == torch.tensor(DUMMY_BOX)).all()


# ------------------------------------------------------------------------------ encoder
def test_prompt_and_observation_token_shapes(model):
    enc: MultimodalEncoder = model.encoder
    prompts = [prompt(n=2), prompt("Sweep any", "without exceeding.", n=3)]
    with torch.no_grad():
        tokens, mask = enc.encode_prompt(prompts)
        tok = enc.prompt.tokenizer
        lengths = [len(tok(p["segments"][0][1].strip())["input_ids"]) + len(tok(p["segments"][2][1].strip())
                   ["input_ids"]) + V * n + 1 for p, n in zip(prompts, (2, 3))]  # text + objects + </s>
        assert tokens.shape == (2, max(lengths), 32) and mask.sum(1).tolist() == lengths
        rgb, seg = scene([1, 3, 0], extra_ids=(16,))
        ids = [[10], [10, 11, 12], []]
        obs, obs_mask = enc.encode_observation(rgb, seg, torch.tensor([0, 1, 0]), ids)
        assert obs.shape == (3, V * 3, 32) and obs_mask.sum(1).tolist() == [V * 1, V * 3, 0]
        assert (obs[~obs_mask] == 0).all()
        other, _ = enc.encode_observation(rgb, seg, torch.tensor([1, 1, 0]), ids)  # end effector one-hot
        assert not torch.allclose(obs[0, :2], other[0, :2]) and torch.allclose(obs[1], other[1])


def test_pretrained_text_encoder_loads_from_local_path(tmp_path):
    from transformers import T5Config, T5EncoderModel

    tok = build_prompt_tokenizer(corpus_lines(), 400)
    t5 = T5EncoderModel(T5Config(vocab_size=len(tok), d_model=48, d_kv=8, d_ff=64, num_layers=1, num_heads=2,
                                 pad_token_id=0, eos_token_id=1, decoder_start_token_id=0))
    t5.save_pretrained(tmp_path)
    tok.save_pretrained(tmp_path)
    cfg = preset_config("cpu-tiny", "prompt_encoder", text_encoder_path=str(tmp_path))
    enc = PromptEncoder(cfg, ObjectEncoder(preset_config("cpu-tiny", "object_encoder")))
    assert enc.t5.config.d_model == 48
    for name, w in t5.state_dict().items():
        assert torch.equal(enc.t5.state_dict()[name], w), name
    with torch.no_grad():
        tokens, mask = enc([prompt()])
    assert tokens.shape[-1] == 32 and mask.all()  # T5's 48 mapped to embed_dim 32
    with pytest.raises(FileNotFoundError, match="text_encoder_path"):
        PromptEncoder(cfg.replace(text_encoder_path=str(tmp_path / "missing")), enc.object_encoder)


# ------------------------------------------------------------------------------ alignment
def test_alignment_depends_on_current_observation_and_prompt(model):
    enc, align = model.encoder, model.alignment
    assert isinstance(align, SemanticAlignment)
    x0, s0 = scene([3, 2], seed=1)
    x1, s1 = scene([3, 2], seed=2)
    x2, s2 = scene([3, 2], seed=3)  # the same objects elsewhere
    ee = torch.tensor([0, 1])
    with torch.no_grad():
        p, pm = enc.encode_prompt([prompt(), prompt()])
        o0, m0 = enc.encode_observation(x0, s0, ee)
        o1, m1 = enc.encode_observation(x1, s1, ee)
        o2, m2 = enc.encode_observation(x2, s2, ee)
        z = align(o0, m0, o1, m1, p, pm)
        assert z.shape == (2, 32) and torch.isfinite(z).all()
        assert not torch.allclose(z, align(o0, m0, o2, m2, p, pm), atol=1e-4)  # x_i changed
        q, qm = enc.encode_prompt([prompt("Sweep any", "without exceeding."), prompt(n=1)])
        changed = align(o0, m0, o1, m1, q, qm)
        assert all(not torch.allclose(z[b], changed[b], atol=1e-4) for b in range(2))  # prompt changed
        single = align(o0[1:], m0[1:], o1[1:], m1[1:], p[1:], pm[1:])
        assert torch.allclose(single[0], z[1], atol=1e-5)  # a sample's z_align ignores its batch's padding


def test_box_fourier_features():
    cfg = preset_config("cpu-tiny", "object_encoder")
    boxes = torch.tensor([[0.25, 0.5, 0.1, 0.2], [0.75, 0.5, 0.1, 0.2]])
    assert torch.equal(ObjectEncoder(cfg).box_features(boxes), boxes)  # bands 0: the raw box
    enc = ObjectEncoder(cfg.replace(bbox_fourier_bands=3))
    f = enc.box_features(boxes)
    assert f.shape == (2, 4 + 2 * 4 * 3) and torch.equal(f[:, :4], boxes)
    angles = torch.pi * boxes[:, :, None] * torch.tensor([1.0, 2.0, 4.0])  # (N, 4 coords, 3 bands)
    assert torch.allclose(f[:, 4:16], angles.flatten(1).sin(), atol=1e-6)
    assert torch.allclose(f[:, 16:], angles.flatten(1).cos(), atol=1e-6)
    x, s = scene([2], seed=1)
    with torch.no_grad():
        tokens = enc(enc.find(x[0], s[0]))
    assert tokens.shape == (2 * V, 32) and torch.isfinite(tokens).all()
    assert preset_config("cpu-small", "object_encoder").bbox_fourier_bands == 6


def test_mask_decoder_loss_falls():
    torch.manual_seed(0)
    model = AlignmentModel(preset_configs("cpu-tiny")).train()
    x0, s0 = scene([3, 2], seed=1)
    x1, s1 = scene([3, 2], seed=2)
    target = (s0 != s1).clone()
    target[1] = False  # nothing changes for the second sample
    prompts, ee = [prompt(), prompt(n=1)], torch.tensor([0, 1])
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(30):
        z, _, _ = model.align(x0, s0, x1, s1, ee, prompts)
        logits = model.mask_decoder(z)
        assert logits.shape == (2, V, H, H)
        loss = model.mask_decoder.loss(logits, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0], losses


def pretraining_batch(with_objects: bool = True) -> dict:
    """A two-sample `KeyframeDataset`-like batch: x_0 = x_(i-1), then two other scenes; the
    second sample is the last step of its chain."""
    x0, s0 = scene([2, 3], seed=1)
    x1, s1 = scene([2, 3], seed=2)
    x2, s2 = scene([2, 3], seed=3)
    batch = {"x0": x0, "seg0": s0, "x_prev": x0, "seg_prev": s0, "x_cur": x1, "seg_cur": s1, "x_next": x2,
             "seg_next": s2, "residual_mask": s0 != s1, "is_last": torch.tensor([False, True]),
             "step": torch.tensor([1, 2]), "horizon": torch.tensor([3, 2]), "end_effector": torch.tensor([0, 1]),
             "prompt": [prompt(), prompt(n=3)]}
    if with_objects:
        batch["objects"] = [{10: {}, 11: {}}, {10: {}, 11: {}, 12: {}}]
    return batch


def test_progress_head_and_pretraining_step(model):
    head = ProgressHead(preset_config("cpu-tiny", "progress_head"))
    done, progress = head(torch.randn(4, 32))
    assert done.shape == progress.shape == (4,) and ((progress >= 0) & (progress <= 1)).all()
    assert isinstance(model.mask_decoder, MaskDecoder)
    batch = pretraining_batch()
    model.zero_grad()
    loss, info = model(batch)
    assert torch.isfinite(loss) and info["batch"] == 4
    assert {"mask_loss", "mask_loss_blind", "progress_loss", "done_acc", "z_spread"} <= set(info)
    assert info["z_spread"] > 0.01  # an untrained S gives each sample its own z_align
    loss.backward()  # the gradient reaches every part: ViT, box MLPs, adapter, T5, S, both heads
    for name, module in [("vit", model.encoder.object_encoder.vit), ("bbox", model.encoder.object_encoder.bbox_mlp),
                         ("adapter", model.encoder.prompt.adapter), ("t5", model.encoder.prompt.t5),
                         ("obs", model.encoder.observation.proj), ("alignment", model.alignment),
                         ("mask_decoder", model.mask_decoder), ("progress_head", model.progress_head)]:
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), name


def test_pretraining_mask_loss_is_the_decoders_loss_over_both_streams(model):
    """forward encodes the prompt and x_0 once for both streams: the same loss as S(x_0, x_(i-1))
    and S(x_0, x_i) computed each on its own."""
    from cotd_maniskill.residual import residual_mask
    batch = pretraining_batch()
    x0, s0, x1, s1, x2, s2 = (batch[k] for k in ("x0", "seg0", "x_cur", "seg_cur", "x_next", "seg_next"))
    ids = [[10, 11], [10, 11, 12]]
    with torch.no_grad():
        _, info = model(batch)
        ee = batch["end_effector"]
        z_prev, _, _ = model.align(x0, s0, x0, s0, ee, batch["prompt"], ids)
        z_cur, _, _ = model.align(x0, s0, x1, s1, ee, batch["prompt"], ids)
        next_mask = residual_mask(x1, x2, s1, s2, 8) & ~batch["is_last"].view(-1, 1, 1, 1)
        expected = model.mask_decoder.loss(model.mask_decoder(torch.cat([z_prev, z_cur])),
                                           torch.cat([batch["residual_mask"], next_mask]))
    assert info["mask_loss"] == pytest.approx(expected.item(), rel=1e-5)


def test_blind_mask_loss_is_the_best_sample_blind_map():
    dec = MaskDecoder(preset_config("cpu-tiny", "mask_decoder", pos_weight=5.0))
    g = torch.Generator().manual_seed(0)
    target = torch.rand(6, V, H, H, generator=g) < 0.2
    blind = dec.blind_loss(target)
    share = target.float().mean(0, keepdim=True)
    best = torch.logit((5 * share / (5 * share + 1 - share)).clamp(1e-6, 1 - 1e-6)).expand_as(target)
    assert torch.allclose(blind, dec.loss(best, target))
    for shift in (-0.3, 0.3):  # any other sample-blind map does worse
        assert dec.loss(best + shift, target) > blind
    assert dec.loss(torch.where(target, 8.0, -8.0), target) < 0.01 * blind  # a map that knows each sample: far below


def test_z_spread_is_zero_when_z_align_ignores_the_sample(model):
    batch = pretraining_batch(with_objects=False)  # no object table: the grounding module (needs it) is off
    torch.manual_seed(0)
    collapsed = AlignmentModel(preset_configs("cpu-tiny", {"grounding": {"enabled": False}})).eval()
    with torch.no_grad():
        assert collapsed(batch)[1]["z_spread"] > 0.01
        collapsed.alignment.align.norm.weight.zero_()  # z_align = the LayerNorm's bias, whatever the input
        assert collapsed(batch)[1]["z_spread"] < 1e-6


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = AlignmentModel(preset_configs("cpu-tiny")).eval()
    path = model.save_pretrained(tmp_path / "ckpt")
    loaded = AlignmentModel.from_pretrained(path).eval()
    x0, s0 = scene([2], seed=1)
    x1, s1 = scene([2], seed=2)
    with torch.no_grad():
        z, _, _ = model.align(x0, s0, x1, s1, torch.tensor([0]), [prompt()])
        z2, _, _ = loaded.align(x0, s0, x1, s1, torch.tensor([0]), [prompt()])
    assert torch.equal(z, z2)
    assert loaded.encoder.prompt.tokenizer.get_vocab() == model.encoder.prompt.tokenizer.get_vocab()
