"""Deterministic, non-degenerate random weights for fixtures.

Every tensor is drawn from its own generator seeded with (seed, crc32(name)), so adding a module
does not change the others. No path is silently zero: AdaLN-Zero modulations, gates and every
other zero-initialised layer get non-zero random values; BatchNorm running statistics are random
(mean ~ N(0, 0.1^2), var ~ U(0.5, 1.5)) so that BN folding is exercised.
"""
import math
import zlib

import torch


def _gen(seed, name):
    return torch.Generator().manual_seed((seed * 1000003 + zlib.crc32(name.encode())) % (2 ** 63))


def fixture_init_(model, seed=0):
    sd = model.state_dict()
    with torch.no_grad():
        for name in sorted(sd):
            t = sd[name]
            g = _gen(seed, name)
            if name.endswith("num_batches_tracked"):
                t.fill_(1000)
                continue
            shape = t.shape
            if name.endswith("running_mean"):
                t.copy_(0.1 * torch.randn(shape, generator=g))
            elif name.endswith("running_var"):
                t.copy_(0.5 + torch.rand(shape, generator=g))
            elif name in ("mean", "std"):
                continue  # fixed ImageNet buffers
            elif t.dim() >= 2 and not name.endswith(("pos_embed", "cls_token", "mask_token")):
                if ".resize_layers.0." in name or ".resize_layers.1." in name or (
                        "conv3_up" in name or "conv2_up" in name or "conv1_up" in name):
                    fan_in = t.shape[0] * (t[0, 0].numel() if t.dim() > 2 else 1)
                    fan_in = max(1, fan_in // 4)  # transposed: each output sees ~in*k/stride^2
                else:
                    fan_in = t[0].numel()
                std = 1.0 / math.sqrt(fan_in)
                if name == "stage1.classifier.weight":
                    std *= 30.0  # make the soft-argmin distribution peaked
                elif "dec_head" in name or "dec_skip" in name:
                    std *= 0.05  # keep DiT velocities at a few pixels
                elif "adaLN" in name:
                    std *= 0.5
                t.copy_(std * torch.randn(shape, generator=g))
            elif name.endswith(("pos_embed", "cls_token", "mask_token")):
                t.copy_(0.1 * torch.randn(shape, generator=g))
            elif name.endswith("bias"):
                t.copy_(0.05 * torch.randn(shape, generator=g))
            else:  # norm weights, LayerScale gammas
                t.copy_(1.0 + 0.1 * torch.randn(shape, generator=g))
    return model
