"""The DbP network: shapes, hole handling, normalisation, variants, pretrained weights, model files."""

import pytest
import torch
import torchvision

from model.io import load_model, save_model
from model.network import build_network, count_parameters, load_pretrained


def _inputs(b=2, h=40, w=56, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 255, (b, 3, h, w), dtype=torch.uint8, generator=g)
    depth = 0.8 + 0.1 * torch.rand(b, 1, h, w, generator=g)
    return rgb, depth


def test_outputs_are_full_resolution_with_positive_variance_for_any_size():
    net = build_network("small").eval()
    rgb, depth = _inputs(h=40, w=56)  # not multiples of 32
    z, v = net(rgb, depth)
    assert z.shape == v.shape == (2, 1, 40, 56)
    assert z.dtype == v.dtype == torch.float32
    assert (v > 0).all() and torch.isfinite(z).all()


def _holey_inputs():
    rgb, depth = _inputs()
    depth[0, :, :10] = float("nan")
    depth[0, :, 10:20] = 0.0
    depth[1] = float("nan")
    return rgb, depth


def test_holes_in_the_depth_give_finite_outputs():
    net = build_network("small", depth_ref=0.77).eval()
    with torch.no_grad():
        z, v = net(*_holey_inputs())
    assert torch.isfinite(z).all() and torch.isfinite(v).all()


def test_the_depth_reference_is_the_valid_median_else_the_datasets():
    net = build_network("small", depth_ref=0.77).eval()
    _, depth = _holey_inputs()
    with torch.no_grad():
        ref = net.reference(depth)
    assert ref[1].item() == pytest.approx(0.77)
    assert ref[0].item() == pytest.approx(depth[0][depth[0] > 0].median().item(), abs=1e-6)


def test_depth_is_predicted_relative_to_the_per_image_median():
    """Moving the whole scene 10 cm away moves the prediction by exactly 10 cm (outputs stay O(1))."""
    net = build_network("small").eval()
    rgb, depth = _inputs()
    with torch.no_grad():
        z0, v0 = net(rgb, depth)
        z1, v1 = net(rgb, depth + 0.1)
    assert torch.allclose(z1 - z0, torch.full_like(z0, 0.1), atol=1e-5)
    assert torch.allclose(v0, v1)


def test_the_rgb_only_variant_has_no_depth_path():
    net = build_network("small", use_depth=False, depth_ref=0.9).eval()
    assert net.depth_encoder is None
    assert count_parameters(net) < count_parameters(build_network("small"))
    rgb, depth = _inputs()
    with torch.no_grad():
        assert torch.equal(net(rgb, depth)[0], net(rgb, None)[0])


def test_the_small_backbone_has_1_to_3_million_parameters():
    assert 1e6 < count_parameters(build_network("small")) < 3e6


def test_backbones_are_selected_by_name():
    net = build_network("resnet18", use_depth=False)
    assert net.rgb_encoder.body.layer4[0].conv1.in_channels == 256
    with pytest.raises(ValueError, match="unknown 'resnet7'"):
        build_network("resnet7")


def test_coco_detection_backbone_weights_load_into_both_encoders(tmp_path):
    """torchvision's R-CNN ResNet-50-FPN state dict layout (`backbone.body.*`, `backbone.fpn.*`, and the
    detection heads, which are ignored). The backbone is the one `fasterrcnn_resnet50_fpn` builds."""
    from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

    bb = resnet_fpn_backbone(backbone_name="resnet50", weights=None, trainable_layers=5)
    sd = {"backbone." + k: v for k, v in bb.state_dict().items()}
    sd["rpn.head.conv.0.0.weight"] = torch.zeros(256, 256, 3, 3)
    path = tmp_path / "frcnn.pth"
    torch.save(sd, path)
    net = build_network("resnet50", pretrained=path)
    rgb_sd, d_sd = net.rgb_encoder.state_dict(), net.depth_encoder.state_dict()
    for key in ("body.layer3.2.conv2.weight", "fpn.inner_blocks.1.0.weight", "fpn.layer_blocks.3.0.bias"):
        assert torch.equal(rgb_sd[key], sd["backbone." + key]) and torch.equal(d_sd[key], sd["backbone." + key])
    w = sd["backbone.body.conv1.weight"]
    assert torch.equal(rgb_sd["body.conv1.weight"], w)
    assert torch.allclose(d_sd["body.conv1.weight"][:, 0], w.mean(1))  # depth: the RGB filters' mean
    assert not d_sd["body.conv1.weight"][:, 1].any()  # validity channel starts at zero


def test_weights_for_another_backbone_are_refused_by_key(tmp_path):
    path = tmp_path / "r18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    with pytest.raises(ValueError, match=r"body\.conv1\.weight has shape"):
        load_pretrained(build_network("small"), path)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read"):
        load_pretrained(build_network("small"), tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_pretrained(build_network("small"), tmp_path / "missing.pth")


def test_model_file_round_trip(tmp_path):
    net = build_network("small", depth_ref=0.8).eval()
    save_model(tmp_path / "m.pt", net, (40, 56), {"metrics": {"test_rmse_mm": 3.0}})
    back, header = load_model(tmp_path / "m.pt")
    rgb, depth = _inputs()
    with torch.no_grad():
        assert torch.equal(net(rgb, depth)[0], back(rgb, depth)[0])
    assert header["input_size"] == [40, 56] and header["info"]["metrics"]["test_rmse_mm"] == 3.0
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a DbP model file"):
        load_model(tmp_path / "other.pt")
