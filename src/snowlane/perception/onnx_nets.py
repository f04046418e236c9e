"""The perception nets as ONNX graphs (``snowlane export perception --onnx DIR``, the car's ``--engine onnx``).

* ``desnow.onnx``: ``image`` (1, H, W, 3) uint8 -> ``desnowed`` (1, H, W, 3) uint8, the rounding to 8 bits
  inside the graph, exactly as the torch pipeline rounds before the DCNN;
* ``centerline.onnx``: ``image`` (1, H, W, 3) uint8 -> ``coefficients`` (1, 4), c0..c3 in metres.

H, W are the DCNN's input (128 x 128 shipped); the pipeline resizes the camera frame first, as with torch.
"""

from __future__ import annotations

import io
import warnings

import torch
from torch import nn

OPSET = 17


class _Desnow(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        x = image.permute(0, 3, 1, 2).float() / 255.0
        y = self.net(x)
        return torch.floor(y * 255.0 + 0.5).to(torch.uint8).permute(0, 2, 3, 1)


class _Centerline(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net(image.permute(0, 3, 1, 2).float() / 255.0)


def _export(module: nn.Module, h: int, w: int, out_name: str) -> bytes:
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice and RNN warnings
        torch.onnx.export(module.eval(), (torch.zeros((1, h, w, 3), dtype=torch.uint8),), buf, dynamo=False,
                          opset_version=OPSET, input_names=["image"], output_names=[out_name])
    return buf.getvalue()


def export_desnow_onnx(net, h: int, w: int) -> bytes:
    return _export(_Desnow(net), h, w, "desnowed")


def export_centerline_onnx(net) -> bytes:
    h, w = (int(v) for v in net.input_hw)
    return _export(_Centerline(net), h, w, "coefficients")
