"""The DbP network: RGB and depth FPN encoders merged by addition, a transposed-convolution decoder, and
per-pixel depth `Z_hat` (m) and variance `V_hat` (m^2) heads.

Input normalisation (all inside the module, so training, inference and a saved model agree):
- RGB: uint8 or float in [0, 1], then ImageNet mean/std (what torchvision's pretrained weights expect).
- Depth: metres; NaN, 0 or negative = hole. The encoder sees two channels: `(D - ref) / scale`, clipped to
  +-5 and 0 at holes, and the 0/1 validity mask. `ref` is the per-image median of the valid sensor depth
  (robust to holes and outliers); an RGB-only net, or an image with no valid pixel, uses the dataset reference
  `depth_ref` (the train split's mean target) kept as a buffer. `scale` (`depth_scale`, m) is a constant.
- Outputs: the heads predict `z_n`, `v_n` in units of `scale`; `Z_hat = ref + scale * z_n` and
  `V_hat = scale^2 * (softplus(v_n) + eps)`, computed in float32 so mixed precision cannot round depth.
- With `input_skip` (default) the normalised inputs are also concatenated to the decoder's features at full
  resolution, before its 3x3 convolutions: with only stride-4 pyramid features the decoder blurs item edges
  by a pixel or two, which at a training width of 32-64 px costs most of the error near edges.
Any input size works: inputs are padded to a multiple of 32 (the deepest stride) and outputs cropped.
- `ref` may be given to `forward` (B,) m: a crop of a frame (model.data.crop_batch) is normalised by its whole
  frame's median, so that the crop's output at a pixel is the whole frame's (the network is fully convolutional).
- The physics prior (`prior`, model/prior.py): `cup_min_channel` adds the sensor depth's minimum over the cup's
  footprint as two more depth-encoder channels (normalised like depth, and its validity); `cup_min_residual`
  predicts `Z_hat = P + scale * z_n` over that minimum `P` (the reference where `P` is a hole; `P` clipped to
  the reference +- DEPTH_CLIP scale, as the depth input is) with the depth
  head starting at zero, so an untrained network predicts the prior. `prior_fx_px` is the focal length in
  pixels at the network's input resolution (model.pt's `input_size`).
- The cell's geometry (`geometry`, model/geometry.py: the bins' boxes, the camera's pose, with `camera` its native
  intrinsics and size): with `plausibility` the sensor readings it rules out become holes before anything reads the
  depth (the reference, the prior, the encoder); with `geometry_channels` the depth encoder also sees the empty bin's
  surface depth (normalised like depth), the floor mask, the wall distance (clipped at WALL_SCALE) and the ray's
  direction. The maps are computed for the input's pixels: a resize of the native frame, or with `origin` (B, 2)
  native crops at (x0, y0), and `flip` (B, 2) says which samples an augmentation flipped.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.resnet import BasicBlock, conv1x1

from model.geometry import CellGeometry, geometry_maps, native_grid, plausible
from model.prior import PRIORS, WORLD_MARGIN, WORLD_PRIORS, bins_extent, footprint_min, world_crossings, world_footprint

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_CLIP = 5.0  # normalised depth input range: +-5 depth_scale around the reference
WALL_SCALE = 0.05  # m: the wall-distance channel is wall / WALL_SCALE, clipped to +-1 (the cup's reach and a bit)
GEOMETRY_CHANNELS = 5  # surface depth, floor mask, wall distance, ray x, ray y
_RETURN_LAYERS = {"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"}
# name: (stage channels of layer1..layer4, FPN width)
BACKBONES = {
    "small": ((16, 32, 64, 128), 64),
    "resnet18": ((64, 128, 256, 512), 128),
    "resnet34": ((64, 128, 256, 512), 128),
    "resnet50": ((256, 512, 1024, 2048), 256),
    "resnet101": ((256, 512, 1024, 2048), 256),
}


@dataclass(frozen=True)
class NetConfig:
    """Everything needed to rebuild the architecture (saved with every model file)."""

    backbone: str = "small"
    use_depth: bool = True
    depth_scale: float = 0.1  # m: one output unit
    depth_ref: float = 1.0  # m: reference when no sensor depth is used or available
    var_eps: float = 1e-6  # in units of depth_scale^2
    input_skip: bool = True  # the normalised inputs (RGB, depth, validity) also enter the full-resolution convs
    prior: str = "none"  # none | cup_min_channel | cup_min_residual | cup_world_residual | cup_cross_residual (model/prior.py)
    prior_fx_px: float = 0.0  # focal length (px) at the input resolution; needed by a prior
    cup_radius: float = 0.017  # m: half the suction cup's diameter
    # m: with a world prior, the prior at the cup's radius +- prior_band as two more depth channels (their offsets
    # from the prior): where an edge lies near the rim, whether the rim catches it is uncertain by a pixel's footprint
    prior_band: float = 0.0
    geometry: dict | None = None  # the cell's geometry (model.geometry.CellGeometry.to_meta, T_base_cam set)
    camera: dict | None = None  # the native frame: fx, fy, ppx, ppy (px), width, height
    plausibility: bool = False  # readings the geometry rules out become holes (needs geometry)
    plausible_margin: float = 0.015  # m past either bound that a reading may lie (the sensor's noise)
    geometry_channels: bool = False  # the geometry's maps as depth-encoder channels (needs geometry)

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone: unknown {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0 m (got {self.depth_scale})")
        if self.prior not in PRIORS:
            raise ValueError(f"prior: unknown {self.prior!r}; choose one of {', '.join(PRIORS)}")
        if self.prior != "none" and not (self.use_depth and self.prior_fx_px > 0 and self.cup_radius > 0):
            raise ValueError(f"prior {self.prior} needs use_depth, prior_fx_px > 0 and cup_radius > 0 "
                             f"(got {self.use_depth}, {self.prior_fx_px}, {self.cup_radius})")
        if self.prior_band and not (self.prior in WORLD_PRIORS and 0 < self.prior_band < self.cup_radius):
            raise ValueError(f"prior_band {self.prior_band} needs a world prior and 0 < prior_band < cup_radius ({self.cup_radius})")
        if self.prior in WORLD_PRIORS and not (self.geometry and self.camera):
            raise ValueError(f"prior {self.prior} needs the cell's geometry and the camera (the store's cell_geometry meta)")
        if (self.plausibility or self.geometry_channels) and not (self.use_depth and self.geometry and self.camera):
            raise ValueError("plausibility and geometry_channels need use_depth, the cell's geometry and the camera")

    def to_dict(self) -> dict:
        return asdict(self)


class SmallResNet(nn.Module):
    """A ResNet-18-shaped trunk (BasicBlocks, [2, 2, 2, 2]) at a fraction of the width, for CPU work."""

    def __init__(self, in_channels: int = 3, width: int = 16):
        super().__init__()
        self.inplanes = width
        self.conv1 = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(width, 2, 1)
        self.layer2 = self._make_layer(width * 2, 2, 2)
        self.layer3 = self._make_layer(width * 4, 2, 2)
        self.layer4 = self._make_layer(width * 8, 2, 2)

    def _make_layer(self, planes: int, blocks: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self.inplanes != planes:
            down = nn.Sequential(conv1x1(self.inplanes, planes, stride), nn.BatchNorm2d(planes))
        layers = [BasicBlock(self.inplanes, planes, stride, down)]
        self.inplanes = planes
        layers += [BasicBlock(planes, planes) for _ in range(blocks - 1)]
        return nn.Sequential(*layers)


def _trunk(name: str, in_channels: int) -> nn.Module:
    if name == "small":
        return SmallResNet(in_channels)
    net = getattr(torchvision.models, name)(weights=None)
    if in_channels != 3:
        net.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
    return net


def make_encoder(name: str, in_channels: int) -> BackboneWithFPN:
    stages, width = BACKBONES[name]
    return BackboneWithFPN(_trunk(name, in_channels), dict(_RETURN_LAYERS), list(stages), width)


def _up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def _conv3(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Decoder(nn.Module):
    """Top-down over the pyramid (stride 32 -> 4, adding each level), then to full resolution."""

    def __init__(self, c: int, skip_channels: int = 0):
        super().__init__()
        self.lateral_up = nn.ModuleList([_up(c, c) for _ in range(3)])
        self.to_full = nn.Sequential(_up(c, c // 2), _up(c // 2, c // 4))
        self.refine = nn.Sequential(_conv3(c // 4 + skip_channels, c // 4), _conv3(c // 4, c // 4))
        self.out_channels = c // 4

    def forward(self, feats: list[torch.Tensor], skip: torch.Tensor | None = None) -> torch.Tensor:
        x = feats[-1]
        for up, lateral in zip(self.lateral_up, reversed(feats[:-1])):
            x = up(x) + lateral
        x = self.to_full(x)
        if skip is not None:
            x = torch.cat([x, skip.to(x.dtype)], 1)
        return self.refine(x)


class DbPNet(nn.Module):
    """`forward(rgb (B,3,H,W), depth (B,1,H,W) m) -> (Z_hat (B,1,H,W) m, V_hat (B,1,H,W) m^2)`."""

    def __init__(self, cfg: NetConfig = NetConfig()):
        super().__init__()
        self.cfg = cfg
        depth_channels = 4 if cfg.prior == "cup_min_channel" else 2  # (depth, valid) [+ (prior, valid)]
        depth_channels += GEOMETRY_CHANNELS if cfg.geometry_channels else 0
        depth_channels += 2 if cfg.prior_band else 0
        depth_channels += 2 if cfg.prior == "cup_cross_residual" else 0
        self.geom = CellGeometry.from_meta(cfg.geometry) if cfg.geometry else None
        self._maps_cache: dict = {}
        self.rgb_encoder = make_encoder(cfg.backbone, 3)
        self.depth_encoder = make_encoder(cfg.backbone, depth_channels) if cfg.use_depth else None
        self.skip = cfg.input_skip
        self.decoder = Decoder(BACKBONES[cfg.backbone][1], (3 + depth_channels if cfg.use_depth else 3) if self.skip else 0)
        c = self.decoder.out_channels
        self.head_z = nn.Conv2d(c, 1, 1)
        self.head_v = nn.Conv2d(c, 1, 1)
        # a residual over the prior starts at zero: the untrained network predicts the prior itself
        if cfg.prior in ("cup_min_residual", *WORLD_PRIORS):
            nn.init.zeros_(self.head_z.weight)
        else:
            nn.init.normal_(self.head_z.weight, std=1e-3)
        nn.init.zeros_(self.head_z.bias)
        nn.init.normal_(self.head_v.weight, std=1e-3)
        nn.init.constant_(self.head_v.bias, 0.5413)  # softplus^-1(1): start at one unit of variance
        self.register_buffer("depth_ref", torch.tensor(float(cfg.depth_ref)))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def reference(self, depth: torch.Tensor | None) -> torch.Tensor:
        """(B,) depth reference in metres: the per-image median of valid depth, else `depth_ref`."""
        if depth is None or not self.cfg.use_depth:
            return self.depth_ref.float().expand(1 if depth is None else depth.shape[0])
        d = depth.float().flatten(1)
        d = torch.where(d > 0, d, torch.nan)
        med = torch.nanmedian(d, dim=1).values
        return torch.where(torch.isnan(med), self.depth_ref.float(), med)

    def maps(self, h: int, w: int, device, origin: torch.Tensor | None = None,
             flip: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The geometry's maps (model/geometry.py) for an (h, w) input, each (1 or B, 1, h, w) on `device`: the whole
        native frame resized, or crops of it at `origin` (B, 2) native (x0, y0); `flip` (B, 2) bool: the samples an
        augmentation flipped (horizontally, vertically), whose maps flip with them. Whole-frame maps are cached."""
        key = (h, w, str(device))
        if origin is None and key in self._maps_cache:
            maps = self._maps_cache[key]
        else:
            cam = self.cfg.camera
            u, v = native_grid(h, w, (int(cam["height"]), int(cam["width"])), origin, device=device)
            maps = {k: m[:, None] for k, m in geometry_maps(self.geom, cam, u, v).items()}
            if origin is None:
                self._maps_cache = {key: maps}
        if flip is not None and bool(flip.any()):
            f = flip.to(device)
            out = {}
            for k, m in maps.items():
                m = m.expand(len(f), -1, -1, -1)
                for col, axis in ((0, -1), (1, -2)):
                    m = torch.where(f[:, col].view(-1, 1, 1, 1), m.flip(axis), m)
                out[k] = m
            maps = out
        return maps

    def plausible_depth(self, depth: torch.Tensor, origin: torch.Tensor | None = None,
                        flip: torch.Tensor | None = None) -> torch.Tensor:
        """(B,1,H,W) m -> the same with the readings the cell's geometry rules out as NaN (`plausibility`),
        else unchanged."""
        if not self.cfg.plausibility:
            return depth
        m = self.maps(depth.shape[-2], depth.shape[-1], depth.device, origin, flip)
        return plausible(depth, m["near"], m["far"], self.cfg.plausible_margin)

    def prior_map(self, depth: torch.Tensor, ref: torch.Tensor, origin: torch.Tensor | None = None,
                  flip: torch.Tensor | None = None, radius: float | None = None) -> torch.Tensor:
        """(B,1,H,W) m: the tooltip's stop over each pixel by the prior (NaN where it has no reading): the sensor
        depth's minimum over the cup's image disc, or (`cup_world_residual`) the highest sensed point within the
        cup's radius in the base frame."""
        if self.cfg.prior in WORLD_PRIORS:
            return world_footprint(*self._world_args(depth, ref, origin, flip, radius))
        return footprint_min(depth, self.cfg.prior_fx_px, self.cfg.cup_radius, fallback_z=ref)

    def _world_args(self, depth, ref, origin, flip, radius=None) -> tuple:
        m = self.maps(depth.shape[-2], depth.shape[-1], depth.device, origin, flip)
        extent = bins_extent(self.geom.bins.values(), WORLD_MARGIN)
        return depth, m["ray_x"], m["ray_y"], self.geom.T_base_cam, radius or self.cfg.cup_radius, extent, ref

    def cross_maps(self, depth: torch.Tensor, ref: torch.Tensor, origin: torch.Tensor | None = None,
                   flip: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(base, [nearest - base, visible-point reading - base]) for `cup_cross_residual`: the mean of the stops
        consistent with a contact seen at each pixel (model/prior.py world_crossings), the visible point's reading
        where none is, and the two other readings' offsets from it (NaN where a reading has none)."""
        args = self._world_args(depth, ref, origin, flip)
        vis = world_footprint(*args)
        near, mean = world_crossings(*args)
        base = torch.where(torch.isfinite(mean), mean, vis)
        return base, [near - base, vis - base]

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None, ref: torch.Tensor | None = None,
                origin: torch.Tensor | None = None, flip: torch.Tensor | None = None):
        if rgb.dim() != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
        b, _, h, w = rgb.shape
        if self.cfg.use_depth:
            if depth is None or depth.shape != (b, 1, h, w):
                raise ValueError(f"depth must be (B, 1, H, W) = {(b, 1, h, w)}, "
                                 f"got {None if depth is None else tuple(depth.shape)}")
        x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
        x = (x - self.mean) / self.std
        if self.cfg.use_depth:
            depth = self.plausible_depth(depth, origin, flip)
        if ref is None or not self.cfg.use_depth:
            ref = self.reference(depth).expand(b)
        else:  # a crop's reference: its whole frame's median (NaN: the frame had no valid depth)
            ref = ref.float().to(x.device).expand(b)
            ref = torch.where(torch.isfinite(ref) & (ref > 0), ref, self.depth_ref.float())
        base = ref.view(b, 1, 1, 1)
        ph, pw = (-h) % 32, (-w) % 32
        x = F.pad(x, (0, pw, 0, ph))
        feats = self.rgb_encoder(x)
        feats = [feats[k] for k in ("0", "1", "2", "3")]
        if self.cfg.use_depth:
            d = depth.float()
            valid = (d > 0) & torch.isfinite(d)
            dn = torch.where(valid, (d - ref.view(b, 1, 1, 1)) / self.cfg.depth_scale, 0.0)
            dn = dn.clamp(-DEPTH_CLIP, DEPTH_CLIP)  # spurious far readings (reflections) stay bounded
            chans = [dn, valid.to(dn.dtype)]
            if self.cfg.prior != "none":
                if self.cfg.prior == "cup_cross_residual":
                    p, offsets = self.cross_maps(d, ref, origin, flip)
                    vis = p + offsets[1]
                    for q in offsets:
                        chans.append(torch.where(torch.isfinite(q), q / self.cfg.depth_scale, 0.0).clamp(-DEPTH_CLIP, DEPTH_CLIP))
                else:
                    p = vis = self.prior_map(d, ref, origin, flip)
                p_ok = torch.isfinite(p)
                if self.cfg.prior == "cup_min_channel":
                    pn = torch.where(p_ok, (p - ref.view(b, 1, 1, 1)) / self.cfg.depth_scale, 0.0)
                    chans += [pn.clamp(-DEPTH_CLIP, DEPTH_CLIP), p_ok.to(dn.dtype)]
                else:  # bounded like the depth input, so one spurious near reading cannot set the base
                    lim = DEPTH_CLIP * self.cfg.depth_scale
                    base = torch.where(p_ok, torch.minimum(torch.maximum(p, base - lim), base + lim), base)
                if self.cfg.prior_band:
                    for r in (self.cfg.cup_radius + self.cfg.prior_band, self.cfg.cup_radius - self.cfg.prior_band):
                        q = self.prior_map(d, ref, origin, flip, radius=r)  # the band around the visible point's reading
                        qn = torch.where(torch.isfinite(q) & torch.isfinite(vis), (q - vis) / self.cfg.depth_scale, 0.0)
                        chans.append(qn.clamp(-DEPTH_CLIP, DEPTH_CLIP))
            if self.cfg.geometry_channels:
                m = self.maps(h, w, d.device, origin, flip)
                sn = ((m["surface"] - ref.view(b, 1, 1, 1)) / self.cfg.depth_scale).clamp(-DEPTH_CLIP, DEPTH_CLIP)
                wall = (m["wall"] / WALL_SCALE).clamp(-1, 1)
                chans += [t.expand(b, 1, h, w).to(dn.dtype) for t in (sn, m["inside"], wall, m["ray_x"], m["ray_y"])]
            xd = F.pad(torch.cat(chans, 1), (0, pw, 0, ph))  # padding reads as holes
            fd = self.depth_encoder(xd)
            feats = [f + fd[k] for f, k in zip(feats, ("0", "1", "2", "3"))]
            skip = torch.cat([x, xd], 1) if self.skip else None
        else:
            skip = x if self.skip else None
        y = self.decoder(feats, skip)[:, :, :h, :w]
        s = self.cfg.depth_scale
        z = base + s * self.head_z(y).float()
        v = (s * s) * (F.softplus(self.head_v(y).float()) + self.cfg.var_eps)
        return z, v


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# ---------------------------------------------------------------------------------- pretrained weights
def _unwrap(sd) -> dict:
    for key in ("model", "state_dict"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError("not a state dict of tensors")
    return sd


def encoder_state_from(sd: dict) -> dict:
    """Map a file's keys onto a `BackboneWithFPN`: torchvision detection models (`backbone.body.*`,
    `backbone.fpn.*`, e.g. Faster/Mask/Keypoint R-CNN ResNet-50-FPN on COCO) or a classification ResNet
    (`conv1.*`, `layer1.*`: the trunk only, the FPN stays random)."""
    if any(k.startswith("backbone.body.") for k in sd):
        return {k[len("backbone."):]: v for k, v in sd.items() if k.startswith(("backbone.body.", "backbone.fpn."))}
    if any(k.startswith("body.") for k in sd):
        return {k: v for k, v in sd.items() if k.startswith(("body.", "fpn."))}
    trunk = ("conv1.", "bn1.", "layer1.", "layer2.", "layer3.", "layer4.")
    return {"body." + k: v for k, v in sd.items() if k.startswith(trunk)}


def load_encoder_weights(encoder: BackboneWithFPN, sd: dict, what: str) -> int:
    """Copy matching tensors into `encoder`; a 3-channel first conv feeding a 2-channel (depth, valid)
    encoder becomes its RGB mean for depth and zeros for validity. Returns the number of tensors loaded."""
    own = encoder.state_dict()
    mapped = encoder_state_from(sd)
    if not mapped:
        raise ValueError(f"{what}: no ResNet/FPN backbone weights found in the file")
    out = {}
    for k, v in mapped.items():
        if k not in own:
            continue  # e.g. FrozenBatchNorm extras, fc
        if k == "body.conv1.weight" and v.shape[1] == 3 and own[k].shape[1] != 3:
            # depth channels get the RGB mean, validity (and the prior, which then starts unused) zeros
            v = torch.cat([v.mean(1, keepdim=True), torch.zeros_like(v[:, :1].expand(-1, own[k].shape[1] - 1, -1, -1))], 1)
        if v.shape != own[k].shape:
            raise ValueError(f"{what}: {k} has shape {tuple(v.shape)} in the file, the network needs "
                             f"{tuple(own[k].shape)} (wrong backbone for this file?)")
        out[k] = v
    if not any(k.startswith("body.") for k in out):
        raise ValueError(f"{what}: none of the file's trunk weights fit this backbone")
    encoder.load_state_dict(out, strict=False)
    return len(out)


def load_pretrained(net: DbPNet, path: str | Path) -> dict:
    """Initialise both encoders from a local weights file (never downloads). Returns what was loaded."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights file {path} does not exist")
    try:
        sd = _unwrap(torch.load(path, map_location="cpu", weights_only=True))
    except Exception as exc:  # a corrupt or foreign file: say which
        raise ValueError(f"pretrained weights {path}: cannot read ({exc})") from None
    info = {"rgb": load_encoder_weights(net.rgb_encoder, sd, str(path))}
    if net.depth_encoder is not None:
        info["depth"] = load_encoder_weights(net.depth_encoder, sd, str(path))
    return info


def build_network(backbone: str = "small", use_depth: bool = True, depth_scale: float = 0.1,
                  depth_ref: float = 1.0, pretrained: str | Path | None = None, input_skip: bool = True,
                  prior: str = "none", prior_fx_px: float = 0.0, cup_radius: float = 0.017, **geometry) -> DbPNet:
    """`geometry`: NetConfig's geometry, camera, plausibility, plausible_margin and geometry_channels."""
    net = DbPNet(NetConfig(backbone=backbone, use_depth=use_depth, depth_scale=depth_scale, depth_ref=depth_ref,
                           input_skip=input_skip, prior=prior, prior_fx_px=prior_fx_px, cup_radius=cup_radius, **geometry))
    if pretrained:
        load_pretrained(net, pretrained)
    return net

