"""Conditioning encoders (maps, planned trajectory, cameras) and the local DINOv2: shapes, modality
dropout, absent modalities, strict weight loading. Tiny configurations, single-threaded, CPU."""
from __future__ import annotations

import dataclasses
import logging

import pytest
import torch

from lopr_models.models import conditioning as C
from lopr_models.models.dinov2 import DINOv2, DINOv2Config, load_dinov2, normalize_images, read_state_dict

torch.set_num_threads(1)

B = 2


def official_keys(cfg: DINOv2Config) -> dict[str, tuple[int, ...]]:
    """The state-dict keys and shapes of the released DINOv2 checkpoints, written out by name (not
    taken from the module under test)."""
    e, p, hid = cfg.embed_dim, cfg.patch_size, int(cfg.embed_dim * cfg.mlp_ratio)
    keys = {"cls_token": (1, 1, e), "pos_embed": (1, (cfg.img_size // p) ** 2 + 1, e), "mask_token": (1, e),
            "patch_embed.proj.weight": (e, 3, p, p), "patch_embed.proj.bias": (e,),
            "norm.weight": (e,), "norm.bias": (e,)}
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        keys.update({b + "norm1.weight": (e,), b + "norm1.bias": (e,),
                     b + "attn.qkv.weight": (3 * e, e), b + "attn.qkv.bias": (3 * e,),
                     b + "attn.proj.weight": (e, e), b + "attn.proj.bias": (e,),
                     b + "ls1.gamma": (e,),
                     b + "norm2.weight": (e,), b + "norm2.bias": (e,),
                     b + "mlp.fc1.weight": (hid, e), b + "mlp.fc1.bias": (hid,),
                     b + "mlp.fc2.weight": (e, hid), b + "mlp.fc2.bias": (e,),
                     b + "ls2.gamma": (e,)})
    return keys


def random_state_dict(cfg: DINOv2Config, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) for k, s in official_keys(cfg).items()}


def tiny(**kw) -> C.ConditioningConfig:
    return C.ConditioningConfig.tiny(**kw)


def full_batch(cfg: C.ConditioningConfig, b: int = B, t_cam: int | None = None, views: int = 6, size: int = 28,
               seed: int = 0) -> dict:
    """A batch with the dataset's layouts: map (B, T, 3, H, W) uint8, trajectory (B, T_F, 3) metres,
    camera (B, T_O, V, 3, h, w) uint8, plus an L-OGM embedding."""
    g = torch.Generator().manual_seed(seed)
    t = cfg.observed + cfg.future
    t_cam = cfg.observed if t_cam is None else t_cam
    return {"map": torch.randint(0, 2, (b, t, 3, 128, 128), generator=g, dtype=torch.uint8),
            "trajectory": torch.cumsum(torch.rand(b, cfg.future, 3, generator=g), 1),
            "camera": torch.randint(0, 256, (b, t_cam, views, 3, size, size), generator=g, dtype=torch.uint8),
            "ogm_embedding": torch.randn(b, t_cam, cfg.camera_slots, cfg.ogm_embed_dim, generator=g)}


# ==================================================================================================
# DINOv2
# ==================================================================================================

def test_vits14_has_the_official_keys_and_shapes():
    cfg = DINOv2Config.vits14()
    assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.patch_size, cfg.mlp_ratio, cfg.img_size) == \
        (384, 12, 6, 14, 4.0, 518)
    model = DINOv2(cfg)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert shapes == official_keys(cfg)
    assert shapes["pos_embed"] == (1, 37 * 37 + 1, 384)
    assert sum(p.numel() for p in model.parameters()) == 22_056_576


def test_tiny_dinov2_patch_tokens_and_interpolation():
    cfg = DINOv2Config.tiny()
    assert official_keys(cfg).keys() == DINOv2(cfg).state_dict().keys()
    torch.manual_seed(0)
    m = DINOv2(cfg).eval()
    x = torch.randn(2, 3, 112, 112)
    with torch.no_grad():
        assert m(x).shape == (2, 64, 48)                                  # the learned 8 x 8 grid
        f = m.forward_features(x)
        assert f["x_norm_clstoken"].shape == (2, 48)
        assert m(torch.randn(1, 3, 28, 42)).shape == (1, 2 * 3, 48)        # interpolated to 2 x 3
        assert m(torch.randn(1, 3, 224, 224)).shape == (1, 256, 48)       # the store's camera size
        # interpolation: the learned grid is returned as it is; another grid is a bicubic resize
        assert torch.equal(m.interpolate_pos_encoding(8, 8, torch.float32), m.pos_embed)
        pe = m.interpolate_pos_encoding(16, 16, torch.float32)
        assert pe.shape == (1, 257, 48) and torch.equal(pe[:, 0], m.pos_embed[:, 0])
        masked = m(x, masks=torch.ones(2, 64, dtype=torch.bool))          # every patch = mask_token
        assert torch.allclose(masked[0], masked[1], atol=1e-5)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        m(torch.randn(1, 3, 30, 28))
    reg = DINOv2(dataclasses.replace(cfg, num_register_tokens=4))
    assert reg.register_tokens.shape == (1, 4, 48) and reg(x[:1]).shape == (1, 64, 48)


def test_normalize_images():
    u = torch.full((1, 3, 2, 2), 255, dtype=torch.uint8)
    assert torch.allclose(normalize_images(u), normalize_images(torch.ones(1, 3, 2, 2)))
    assert torch.allclose(normalize_images(u)[0, :, 0, 0], (1 - torch.tensor([0.485, 0.456, 0.406]))
                          / torch.tensor([0.229, 0.224, 0.225]))


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_load_dinov2_strict(tmp_path, suffix):
    cfg = DINOv2Config.tiny()
    sd = random_state_dict(cfg)
    path = tmp_path / f"dinov2_tiny{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file
        save_file(sd, str(path))
    else:
        torch.save(sd, path)
    model = load_dinov2(path, DINOv2(cfg))
    own = model.state_dict()
    assert all(torch.equal(own[k], v) for k, v in sd.items())


def test_load_dinov2_wrong_key_names_file_and_key(tmp_path):
    cfg = DINOv2Config.tiny()
    sd = random_state_dict(cfg)
    sd["blocks.0.attn.qkv_wrong.weight"] = sd.pop("blocks.0.attn.qkv.weight")
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(ValueError) as e:
        load_dinov2(path, DINOv2(cfg))
    msg = str(e.value)
    assert str(path) in msg and "blocks.0.attn.qkv_wrong.weight" in msg and "blocks.0.attn.qkv.weight" in msg
    assert "unexpected" in msg and "missing" in msg


def test_load_dinov2_other_faults(tmp_path):
    cfg = DINOv2Config.tiny()
    # a ViT-S/14 file into the tiny model: shape mismatches, named
    big = tmp_path / "vits14.pth"
    torch.save({k: torch.zeros(s) for k, s in official_keys(DINOv2Config(depth=2)).items()}, big)
    with pytest.raises(ValueError, match=r"pos_embed has shape \(1, 1370, 384\), the model expects \(1, 65, 48\)"):
        load_dinov2(big, DINOv2(cfg))
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        load_dinov2(tmp_path / "absent.pth", DINOv2(cfg))
    (tmp_path / "w.npz").write_bytes(b"x")
    with pytest.raises(ValueError, match="suffix"):
        load_dinov2(tmp_path / "w.npz", DINOv2(cfg))
    # a training checkpoint: {"teacher": {"backbone.blocks.<chunk>.<i>...": ...}} is unwrapped
    sd = random_state_dict(cfg, seed=1)
    def chunked(k: str) -> str:         # one FSDP chunk: blocks.<i>. -> blocks.0.<i>.
        return "blocks.0." + k[len("blocks."):] if k.startswith("blocks.") else k
    wrapped = {"teacher": {"backbone." + chunked(k): v for k, v in sd.items()}}
    assert "backbone.blocks.0.1.ls2.gamma" in wrapped["teacher"]
    p = tmp_path / "teacher_checkpoint.pth"
    torch.save(wrapped, p)
    assert read_state_dict(p).keys() == sd.keys()
    m = load_dinov2(p, DINOv2(cfg))
    assert torch.equal(m.blocks[1].ls2.gamma, sd["blocks.1.ls2.gamma"])


def test_camera_encoder_says_whether_it_is_pretrained(tmp_path, caplog):
    cfg = tiny()
    with caplog.at_level(logging.WARNING, logger="lopr_models.models.conditioning"):
        enc = C.CameraEncoder(cfg)
    assert not enc.pretrained and "randomly initialised" in caplog.text
    path = tmp_path / "tiny.safetensors"
    from safetensors.torch import save_file
    sd = random_state_dict(cfg.backbone_config, seed=3)
    save_file(sd, str(path))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lopr_models.models.conditioning"):
        enc = C.ConditioningEncoder(tiny(camera_weights=str(path)))
    assert enc.camera_pretrained and "randomly" not in caplog.text
    assert torch.equal(enc.camera.backbone.pos_embed, sd["pos_embed"])
    assert not any(p.requires_grad for p in enc.camera.backbone.parameters())      # frozen by default
    # rebuilding from a checkpoint that holds the weights need not read the file
    rebuilt = C.ConditioningEncoder(tiny(camera_weights=str(tmp_path / "gone.pth")), load_weights=False)
    assert not rebuilt.camera_pretrained
    with pytest.raises(FileNotFoundError):
        C.ConditioningEncoder(tiny(camera_weights=str(tmp_path / "gone.pth")))


# ==================================================================================================
# The encoders
# ==================================================================================================

def test_map_encoder_shapes():
    cfg = tiny()
    enc = C.MapEncoder(cfg)
    m = torch.randint(0, 2, (B, 3, 128, 128), dtype=torch.uint8)
    out = enc(m)
    assert out.shape == (B, cfg.map_grid ** 2, cfg.d_model)
    assert torch.allclose(out, enc(m.float()))
    paper = C.MapEncoder(C.ConditioningConfig())
    assert paper(m[:1].float()).shape == (1, 16, 264)
    with pytest.raises(ValueError, match=r"map must be \(B, 3, H, W\)"):
        enc(torch.zeros(B, 2, 128, 128))


def test_trajectory_encoder_shapes_and_layouts():
    cfg = tiny()
    enc = C.TrajectoryEncoder(cfg)
    traj = torch.randn(B, cfg.future, 3) * 5
    out = enc(traj)
    assert out.shape == (B, cfg.trajectory_tokens, cfg.d_model)
    assert torch.allclose(out, enc(traj.transpose(1, 2)))                       # (B, 3, T) too
    enc3 = C.TrajectoryEncoder(tiny(trajectory_tokens=3))
    assert enc3(traj).shape == (B, 3, cfg.d_model)
    # other lengths: the first T_F positions (an evaluation of 5 -> 30 passes 30), or extended at
    # constant velocity (the last window of an extrapolation)
    assert torch.allclose(enc(torch.cat([traj, torch.randn(B, 15, 3)], 1)), out)
    line = torch.arange(1, 16, dtype=torch.float32)[None, :, None] * torch.tensor([1.5, 0.2, 0.0])
    assert torch.allclose(C.trajectory_btc(line[:, :4], 15), line)
    assert torch.allclose(C.trajectory_btc(line[:, :1], 15), line)
    assert torch.allclose(C.trajectory_btc(line.transpose(1, 2)[:, :, :6], 15), line)
    with pytest.raises(ValueError, match=r"\(B, T, 3\) or \(B, 3, T\)"):
        enc(torch.randn(B, 10, 4))


def test_camera_encoder_shapes():
    cfg = tiny()
    torch.manual_seed(0)
    enc = C.CameraEncoder(cfg).eval()
    bt = full_batch(cfg)
    with torch.no_grad():
        z = enc(bt["camera"], bt["ogm_embedding"], torch.randn(B, 1, cfg.d_model))
        assert z.shape == (B, cfg.camera_slots, cfg.d_model)
        assert enc(bt["camera"]).shape == z.shape                               # no L-OGM, no trajectory
        assert enc(bt["camera"], bt["ogm_embedding"][:, :, 0]).shape == z.shape  # (B, T, D) embedding
        assert enc(bt["camera"][:, -2:], bt["ogm_embedding"]).shape == z.shape   # 2 of 5 frames
        long = torch.cat([bt["camera"][:, :2], bt["camera"]], 1)                # 7 frames: the last 5
        assert torch.allclose(enc(long, bt["ogm_embedding"]), enc(bt["camera"], bt["ogm_embedding"]), atol=1e-6)
        assert enc(bt["camera"][:, :, :3]).shape == z.shape                     # 3 of 6 views
        big = full_batch(cfg, b=1, t_cam=1, size=56)["camera"]                  # resized to 28
        assert enc(big).shape == (1, cfg.camera_slots, cfg.d_model)
        assert enc(torch.rand(1, 1, 6, 3, 28, 28)).shape == (1, cfg.camera_slots, cfg.d_model)   # float 0-1
    with pytest.raises(ValueError, match="camera views"):
        enc(torch.zeros(1, 1, 7, 3, 28, 28, dtype=torch.uint8))
    with pytest.raises(ValueError, match="ogm_embedding"):
        enc(bt["camera"], torch.randn(B, 5, 3, cfg.ogm_embed_dim))


def test_paper_size_counts():
    enc = C.ConditioningEncoder(C.ConditioningConfig())
    c = enc.parameter_counts()
    assert c["camera_backbone"] == 22_056_576
    assert c["trainable"] == c["total"] - c["camera_backbone"]
    assert enc.num_tokens == 16 + 1 + 4
    cam = enc.camera
    assert (len(cam.view_attn.blocks), len(cam.cross_view.blocks), len(cam.time_attn.blocks)) == (1, 4, 4)
    assert all(b.heads == 4 for s in (cam.view_attn, cam.cross_view, cam.time_attn) for b in s.blocks)


# ==================================================================================================
# ConditioningEncoder: layout, absence, dropout
# ==================================================================================================

def test_conditioning_encoder_full_batch():
    cfg = tiny()
    enc = C.ConditioningEncoder(cfg).eval()
    tokens, mask = enc(full_batch(cfg))
    assert tokens.shape == (B, 4 + 1 + 4, cfg.d_model) and mask.shape == (B, 9)
    assert mask.all()
    assert enc.token_layout() == {"map": slice(0, 4), "trajectory": slice(4, 5), "cameras": slice(5, 9)}
    # the map's current frame is used; a (B, 3, H, W) map is the same
    bt = full_batch(cfg)
    bt2 = dict(bt, map=bt["map"][:, cfg.observed - 1])
    assert torch.allclose(enc(bt2).tokens, tokens, atol=1e-6)
    # an evaluation batch of 5 -> 30 (map of 35 frames, 30 planned positions) gives the same tokens
    bt3 = dict(bt, map=torch.cat([bt["map"], bt["map"][:, -15:]], 1),
               trajectory=torch.cat([bt["trajectory"], bt["trajectory"] + 9], 1))
    assert torch.allclose(enc(bt3).tokens, tokens, atol=1e-6)


def test_built_with_cameras_runs_without_them():
    cfg = tiny(fusion_layers=0)
    enc = C.ConditioningEncoder(cfg).eval()
    bt = full_batch(cfg)
    calls = []
    enc.camera.register_forward_hook(lambda *a: calls.append(1))
    for missing in ({k: v for k, v in bt.items() if k != "camera"}, dict(bt, camera=None)):
        tokens, mask = enc(missing)
        assert tokens.shape == (B, enc.num_tokens, cfg.d_model)
        cam = enc.token_layout()["cameras"]
        assert not mask[:, cam].any() and mask[:, :cam.start].all()
        expect = (enc.absent["cameras"] + enc.type_embed["cameras"]).expand(B, -1, -1)
        assert torch.allclose(tokens[:, cam], expect)
    assert not calls                                                        # nothing computed for them
    # only the batch size: every modality absent
    tokens, mask = enc({}, batch_size=3)
    assert tokens.shape == (3, enc.num_tokens, cfg.d_model) and not mask.any()
    with pytest.raises(ValueError, match="batch size"):
        enc({})


def test_per_sample_presence():
    cfg = tiny(fusion_layers=0)
    enc = C.ConditioningEncoder(cfg).eval()
    bt = full_batch(cfg, b=3)
    present = torch.tensor([True, False, True])
    tokens, mask = enc(dict(bt, cameras_present=present))
    cam = enc.token_layout()["cameras"]
    assert torch.equal(mask[:, cam].any(1), present)
    alone = enc({k: v[2:] for k, v in bt.items()}).tokens[0]               # sample 2 on its own
    assert torch.allclose(tokens[2], alone, atol=1e-5)
    assert torch.allclose(tokens[1, cam], enc.absent["cameras"] + enc.type_embed["cameras"])


def test_modality_dropout():
    cfg = tiny(fusion_layers=0, map_dropout=0.5, trajectory_dropout=0.0, camera_dropout=1.0)
    enc = C.ConditioningEncoder(cfg)
    bt = full_batch(cfg, b=8)
    lay = enc.token_layout()
    enc.train()
    g = torch.Generator().manual_seed(0)
    tokens, mask = enc(bt, generator=g)
    kept_map = mask[:, lay["map"]].all(1)
    assert torch.equal(mask[:, lay["map"]].any(1), kept_map)                   # whole blocks
    assert 0 < int(kept_map.sum()) < 8                                         # p = 0.5 of 8: some of each
    assert mask[:, lay["trajectory"]].all() and not mask[:, lay["cameras"]].any()
    absent_map = enc.absent["map"] + enc.type_embed["map"]
    assert torch.allclose(tokens[~kept_map][:, lay["map"]], absent_map.expand(int((~kept_map).sum()), -1, -1))
    # same seed, same draws; the kept samples are encoded as in eval mode (no other randomness here)
    tokens2, mask2 = enc(bt, generator=torch.Generator().manual_seed(0))
    assert torch.equal(mask, mask2) and torch.allclose(tokens, tokens2)
    enc.eval()
    ref = enc(bt).tokens
    assert torch.allclose(tokens[kept_map][:, lay["map"]], ref[kept_map][:, lay["map"]], atol=1e-5)
    # eval mode: no dropout; `drop` forces it in any mode
    assert enc(bt).mask.all()
    t3, m3 = enc(bt, drop={"trajectory": True, "map": torch.tensor([True] + [False] * 7)})
    assert not m3[:, lay["trajectory"]].any() and m3[1:, lay["map"]].all() and not m3[0, lay["map"]].any()
    # gradients reach the trainable parts, not the frozen backbone
    enc.train()
    enc2 = C.ConditioningEncoder(tiny(camera_dropout=0.0))
    enc2.train()
    enc2(bt, generator=torch.Generator().manual_seed(1)).tokens.square().mean().backward()
    assert enc2.camera.to_tokens.weight.grad is not None and enc2.map.proj.weight.grad is not None
    assert all(p.grad is None for p in enc2.camera.backbone.parameters())


def test_trainable_backbone_gets_gradients():
    cfg = tiny(camera_backbone_trainable=True, use_map=False, use_trajectory=False, camera_dropout=0.0)
    enc = C.ConditioningEncoder(cfg).train()
    enc(full_batch(cfg, b=1, t_cam=1)).tokens.sum().backward()
    assert enc.camera.backbone.patch_embed.proj.weight.grad is not None


def test_modalities_switched_off_by_config():
    bt = full_batch(tiny())
    only_map = C.ConditioningEncoder(tiny(use_trajectory=False, use_cameras=False)).eval()
    assert only_map.camera is None and only_map.trajectory is None
    assert only_map(bt).tokens.shape == (B, 4, 24)
    no_cam = C.ConditioningEncoder(tiny(use_cameras=False)).eval()
    assert no_cam(bt).tokens.shape == (B, 5, 24) and "cameras" not in no_cam.token_layout()
    none = C.ConditioningEncoder(tiny(use_map=False, use_trajectory=False, use_cameras=False))
    t, m = none(bt)
    assert t.shape == (B, 0, 24) and m.shape == (B, 0)


def test_config_validation_and_json_round_trip():
    from lopr_models.registry import config_from_dict, config_to_dict
    cfg = tiny(map_channels=[8, 16, 32])
    assert cfg.map_channels == (8, 16, 32)
    again = config_from_dict(C.ConditioningConfig, config_to_dict(cfg))
    assert again == cfg
    assert C.ConditioningConfig().num_tokens == 21 and tiny().num_tokens == 9
    with pytest.raises(ValueError, match="camera_dropout"):
        tiny(camera_dropout=1.5)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        tiny(camera_image_size=30)
    with pytest.raises(ValueError, match="preset"):
        tiny(camera_backbone="vitb99")
    with pytest.raises(ValueError, match="camera_heads"):
        tiny(camera_dim=18)
