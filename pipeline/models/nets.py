"""Network definitions: a compact single-class CCA detector in the spirit of YOLO, and a small UNet.

Both take a (batch, 1, H, W) float tensor of grey levels scaled to 0..1 (see ``pipeline.models.preprocess``)
and are fully convolutional, so H and W only need to be multiples of the network stride (32 for the
detector, 8 for the UNet).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (torch's own conventional alias)


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 convolution, batch norm, ReLU (ReLU: the fastest activation on CPU)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DetectorNet(nn.Module):
    """Backbone to stride 32 with a top-down path to a stride-8 head (an FCOS/YOLO-style anchor-free grid).

    Output: (batch, 5, H/8, W/8): objectness logit and the log distances (left, top, right, bottom) from
    each cell centre to the box edges, in units of the stride.
    """

    stride = 8

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        if not 4 <= width <= 64:
            raise ValueError(f"detector width must be 4..64 channels, got {width}")
        c = width
        self.width = width
        self.s2 = nn.Sequential(conv_bn(1, c, 2), conv_bn(c, c))
        self.s4 = nn.Sequential(conv_bn(c, 2 * c, 2), conv_bn(2 * c, 2 * c))
        self.s8 = nn.Sequential(conv_bn(2 * c, 4 * c, 2), conv_bn(4 * c, 4 * c))
        self.s16 = nn.Sequential(conv_bn(4 * c, 6 * c, 2), conv_bn(6 * c, 6 * c))
        self.s32 = nn.Sequential(conv_bn(6 * c, 8 * c, 2), conv_bn(8 * c, 8 * c), conv_bn(8 * c, 8 * c))
        self.lat16 = nn.Conv2d(8 * c, 6 * c, 1)
        self.mix16 = conv_bn(6 * c, 6 * c)
        self.lat8 = nn.Conv2d(6 * c, 4 * c, 1)
        self.mix8 = conv_bn(4 * c, 4 * c)
        self.head = nn.Sequential(conv_bn(4 * c, 4 * c), nn.Conv2d(4 * c, 5, 1))
        last = self.head[1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        with torch.no_grad():  # a low objectness prior, as RetinaNet/YOLO start with, so early loss is sane
            last.bias.copy_(torch.tensor([-4.0, 1.0, 1.0, 1.0, 1.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f8 = self.s8(self.s4(self.s2(x)))
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        p16 = self.mix16(f16 + F.interpolate(self.lat16(f32), size=f16.shape[-2:], mode="nearest"))
        p8 = self.mix8(f8 + F.interpolate(self.lat8(p16), size=f8.shape[-2:], mode="nearest"))
        return self.head(p8)


class _Double(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(conv_bn(cin, cout), conv_bn(cout, cout))


class UNet(nn.Module):
    """A 4-level UNet (Ronneberger et al. 2015) with bilinear upsampling; one output logit per pixel.

    Parameters
    ----------
    base : channels of the first level; level k has ``base * 2**k``.
    """

    stride = 8

    def __init__(self, base: int = 12) -> None:
        super().__init__()
        if not 4 <= base <= 64:
            raise ValueError(f"UNet base must be 4..64 channels, got {base}")
        b = base
        self.base = base
        self.e1 = _Double(1, b)
        self.e2 = _Double(b, 2 * b)
        self.e3 = _Double(2 * b, 4 * b)
        self.e4 = _Double(4 * b, 8 * b)
        self.d3 = _Double(8 * b + 4 * b, 4 * b)
        self.d2 = _Double(4 * b + 2 * b, 2 * b)
        self.d1 = _Double(2 * b + b, b)
        self.out = nn.Conv2d(b, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.e1(x)
        x2 = self.e2(F.max_pool2d(x1, 2))
        x3 = self.e3(F.max_pool2d(x2, 2))
        x4 = self.e4(F.max_pool2d(x3, 2))
        y = self.d3(torch.cat([F.interpolate(x4, size=x3.shape[-2:], mode="bilinear", align_corners=False), x3], 1))
        y = self.d2(torch.cat([F.interpolate(y, size=x2.shape[-2:], mode="bilinear", align_corners=False), x2], 1))
        y = self.d1(torch.cat([F.interpolate(y, size=x1.shape[-2:], mode="bilinear", align_corners=False), x1], 1))
        return self.out(y)


def fuse_conv_bn(model: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm that follows a convolution in a ``conv_bn`` block into the convolution.

    Same outputs (to float rounding), fewer operations: the inference wrappers call it after loading.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model.eval()
    for module in model.modules():
        if isinstance(module, nn.Sequential):
            children = list(module.children())
            for i in range(len(children) - 1):
                conv, bn = children[i], children[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(conv, bn)
                    module[i + 1] = nn.Identity()
    return model
