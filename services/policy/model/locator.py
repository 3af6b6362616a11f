"""The point locator: a small convolutional network that finds the act point in the head camera's frame.

Why: the backbone's pointer scores 16-px merged tokens of a vision tower trained on 574 table layouts;
on new layouts it misses the small objects by 10-18 px (sessions 35-38), and the reach prior, which
lands with the exact point (the button 7 of 8), presses the neighbouring button on that error. A
convolution is translation-equivariant, so what it learns about a red cube at one place holds at
every other, and a scene costs the simulator ~60 ms to build: thousands of labelled layouts are
cheap. The locator reads the current head frame at full input resolution and the instruction's bag of
token embeddings (FiLM in every block: which object, which colour), and gives, per 4-px cell, a score,
a sub-cell offset and the log depth there. The backbone and its pointer are untouched: the locator's
point and depth replace theirs where the expert and the reach prior read them.

With ``depth_input`` the locator also reads the head camera's metric depth image (the D455 the paper's
robot carries; the simulator renders it) as two more input channels, log depth and where anything was
sensed; its depth output is regressed as before. Why: the depth from colour alone is 1-1.8 cm off on
new layouts (median at the true pixel), and 2 cm toward the camera costs the pick more than half its
grasps (session 43). Adding the sensed depth to a learned offset instead was worse (the offset must
undo the hand or the arm in front of the object, a quarter of the pick's first frames): 2.8 cm.
Measured in closed loop it has not paid yet (27/120 against the colour-only locator's 33/120).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

#: image pixels per locator cell (two stride-2 convolutions)
LOCATOR_STRIDE = 4
#: the log depth (m) the depth channel is centred on (and reads where nothing is sensed)
REFERENCE_LOG_DEPTH = -0.2231  # log(0.8 m): the table seen from the head camera


@dataclass
class LocatorOutput:
    logits: torch.Tensor  # (B, n) score of every cell, row-major over the (H/4, W/4) grid
    offset: torch.Tensor  # (B, n, 2) the point's offset from each cell's centre, in cell units (u, v)
    log_depth: torch.Tensor  # (B, n) log depth (m) along the camera's +z at each cell


class FiLMConv(nn.Module):
    """Conv 3x3 -> GroupNorm -> (1 + gamma) * x + beta from the instruction -> SiLU."""

    def __init__(self, cin: int, cout: int, text_features: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)
        self.norm = nn.GroupNorm(8, cout)
        self.film = nn.Linear(text_features, 2 * cout)
        nn.init.zeros_(self.film.weight)  # an untrained modulation is the identity
        nn.init.zeros_(self.film.bias)

    def forward(self, x: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(text)[..., None, None].chunk(2, dim=1)
        return F.silu(self.norm(self.conv(x)) * (1 + gamma) + beta)


def coord_channels(b: int, h: int, w: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(B, 2, h, w) normalised image coordinates of every pixel's centre, in [0, 1]: depth depends on
    where in the image a cell lies (the camera looks down on the table), which a convolution cannot see."""
    v = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    u = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), 0)[None].expand(b, -1, -1, -1)


def sensed_log_depth(depth: torch.Tensor, image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """((B, 1, H, W) log depth, REFERENCE_LOG_DEPTH where unsensed; (B, 1, H, W) 1 where sensed) of a
    metric depth image; readings outside (0.05, 20) m or non-finite count as unsensed."""
    d = depth.float()
    if d.ndim == 3:
        d = d[:, None]
    if d.ndim != 4 or d.shape[1] != 1 or tuple(d.shape[-2:]) != tuple(image_hw):
        raise ValueError(f"locator depth {tuple(depth.shape)} is not (B, 1, {image_hw[0]}, {image_hw[1]})")
    sensed = torch.isfinite(d) & (d > 0.05) & (d < 20.0)
    log_d = torch.where(sensed, d.clamp(0.05, 20.0).log(), torch.full_like(d, REFERENCE_LOG_DEPTH))
    return log_d, sensed.float()


class PointLocator(nn.Module):
    """(B, 3, H, W) uint8 head frame + (B, D) instruction bag -> :class:`LocatorOutput` on the (H/4, W/4) grid."""

    def __init__(self, text_dim: int, image_hw: tuple[int, int], channels: tuple[int, ...] = (32, 48, 64, 64),
                 text_features: int = 64, depth_input: bool = False) -> None:
        super().__init__()
        h, w = image_hw
        if h % LOCATOR_STRIDE or w % LOCATOR_STRIDE:
            raise ValueError(f"the locator needs an image size divisible by {LOCATOR_STRIDE}, got {w}x{h}")
        if len(channels) < 3 or any(c % 8 for c in channels):
            raise ValueError("locator channels: at least 3 blocks, each a multiple of 8 (GroupNorm of 8)")
        self.image_hw = (h, w)
        self.grid = (h // LOCATOR_STRIDE, w // LOCATOR_STRIDE)
        self.depth_input = bool(depth_input)
        self.text = nn.Sequential(nn.Linear(text_dim, text_features), nn.LayerNorm(text_features), nn.SiLU())
        cin = 5 + 2 * self.depth_input  # RGB + (u, v) [+ log depth, sensed mask]
        blocks = [FiLMConv(cin, channels[0], text_features, stride=2), FiLMConv(channels[0], channels[1], text_features, stride=2)]
        for i in range(2, len(channels)):  # growing dilation: the context a colour and an object need (~55 px)
            blocks.append(FiLMConv(channels[i - 1], channels[i], text_features, dilation=2 ** (i - 1)))
        self.blocks = nn.ModuleList(blocks)
        self.head = nn.Conv2d(channels[-1] + 2, 4, 1)  # score, offset u, offset v, log depth

    def forward(self, image: torch.Tensor, instruction: torch.Tensor, depth: torch.Tensor | None = None) -> LocatorOutput:
        """``depth`` (B, 1, H, W) or (B, H, W) metres along +z, 0 where nothing is sensed: required
        with ``depth_input`` (all zeros: no sensor), refused without."""
        dtype = self.head.weight.dtype
        x = image.to(dtype) / 255.0 if image.dtype == torch.uint8 else image.to(dtype)
        if tuple(x.shape[-2:]) != self.image_hw:
            raise ValueError(f"locator image {tuple(x.shape[-2:])} is not the configured {self.image_hw}")
        b = x.shape[0]
        parts = [x - 0.5, coord_channels(b, *self.image_hw, x.device, dtype)]
        if self.depth_input:
            if depth is None:
                raise ValueError("this locator reads the head camera's depth (depth_input): pass depth")
            log_d, sensed = sensed_log_depth(depth.to(x.device), self.image_hw)
            parts += [(log_d - REFERENCE_LOG_DEPTH).to(dtype), sensed.to(dtype)]
        elif depth is not None:
            raise ValueError("this locator was built without depth_input: it cannot read a depth image")
        x = torch.cat(parts, 1)
        t = self.text(instruction.to(dtype))
        for blk in self.blocks:
            x = blk(x, t)
        gh, gw = self.grid
        y = self.head(torch.cat([x, coord_channels(b, gh, gw, x.device, dtype)], 1)).float().flatten(2)  # (B, 4, n)
        return LocatorOutput(logits=y[:, 0], offset=y[:, 1:3].transpose(1, 2), log_depth=y[:, 3])

    # ----------------------------------------------------------------- cells and points
    def cell_centres(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, 2) normalised (u, v) of the centres of cells (B,)."""
        gh, gw = self.grid
        return torch.stack([(cells % gw).float() + 0.5, torch.div(cells, gw, rounding_mode="floor").float() + 0.5], -1) \
            / torch.tensor([gw, gh], dtype=torch.float32, device=cells.device)

    def cell_of(self, uv: torch.Tensor) -> torch.Tensor:
        """(B,) the cell holding normalised points ``uv`` (B, 2) (clamped into the image)."""
        gh, gw = self.grid
        c = (uv[:, 0].float() * gw).floor().clamp(0, gw - 1).long()
        r = (uv[:, 1].float() * gh).floor().clamp(0, gh - 1).long()
        return r * gw + c

    def _cell_size(self, device: torch.device) -> torch.Tensor:
        gh, gw = self.grid
        return torch.tensor([1.0 / gw, 1.0 / gh], device=device)

    def point(self, out: LocatorOutput, hint: torch.Tensor | None = None, track_px: float = 0.0) -> torch.Tensor:
        """(B, 2) normalised point: the best cell's centre plus its offset. With a ``hint`` (B, 2), the
        point chosen on the previous frame (NaN rows: none), and ``track_px`` > 0, each cell's score
        loses d^2 / (2 track_px^2), d its centre's distance in pixels from the hint: a track, so that a
        hand covering the object or a look-alike scoring higher for a frame does not move the point."""
        logits = out.logits
        if hint is not None and track_px > 0:
            h, w = self.image_hw
            px = torch.tensor([w, h], dtype=torch.float32, device=logits.device)
            centres = self.cell_centres(torch.arange(logits.shape[1], device=logits.device))  # (n, 2)
            hint = hint.to(logits.device, torch.float32)
            d2 = (((centres[None] - hint[:, None]) * px) ** 2).sum(-1)  # (B, n)
            penalty = torch.nan_to_num(d2 / (2.0 * track_px ** 2), nan=0.0)
            logits = logits - penalty
        cell = logits.argmax(1)
        off = out.offset.gather(1, cell[:, None, None].expand(-1, 1, 2)).squeeze(1)
        uv = self.cell_centres(cell) + off.clamp(-1.0, 1.0) * self._cell_size(off.device)
        return uv.clamp(0.0, 1.0)

    def log_depth_at(self, out: LocatorOutput, uv: torch.Tensor) -> torch.Tensor:
        """(B,) log depth of the cells holding ``uv`` (B, 2)."""
        return out.log_depth.gather(1, self.cell_of(uv)[:, None]).squeeze(1)

    def loss(self, out: LocatorOutput, uv: torch.Tensor, z: torch.Tensor, depth_weight: float = 1.0
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Cross-entropy over the cells against the labelled cell, plus L1 on the offset and on log depth
        there (rows are labelled points only: ``uv`` (B, 2) normalised, ``z`` (B,) depth in m)."""
        target = self.cell_of(uv)
        ce = F.cross_entropy(out.logits, target)
        want = (uv.float() - self.cell_centres(target)) / self._cell_size(uv.device)
        off = out.offset.gather(1, target[:, None, None].expand(-1, 1, 2)).squeeze(1)
        l_off = (off - want).abs().mean()
        l_depth = (out.log_depth.gather(1, target[:, None]).squeeze(1) - z.float().clamp_min(1e-3).log()).abs().mean()
        gh, gw = self.grid
        px = ((self.point(out).detach() - uv.float()) * torch.tensor([gw, gh], device=uv.device) * LOCATOR_STRIDE).norm(dim=1)
        metrics = {"loss/locator": float(ce.detach()), "loss/locator_offset": float(l_off.detach()),
                   "loss/locator_depth": float(l_depth.detach()), "locator/err_px": float(px.mean()),
                   "locator/acc": float((out.logits.detach().argmax(1) == target).float().mean())}
        return ce + l_off + depth_weight * l_depth, metrics
