"""Float64 references for nn's gradients, free of ReLU kinks and max-pool near-ties.

  python make_golden.py OUTDIR [--only resnet18|map-encoder]

Needs torch (2.15 was used) and torchvision, in a virtualenv outside the repository.
Writes one small safetensors file per case (model, seed, input size, batch) into OUTDIR;
`golden.rs` reads them. No weights are stored: the weights, the input `x` and the
upstream gradient `g` are drawn in both languages from one counter-based hash
(`hashed` below and in `golden.rs`), exactly, in float32. The file holds what the hash
cannot give: the biases of every layer followed by a ReLU, chosen here so that the
float64 reference is a ground truth for a float32 run.

Why choose them. A float32 forward differs from float64 by about 1e-6. Wherever a ReLU
input lies that close to 0, or two values of a max-pool window that close to each
other, the float32 run takes the other branch. Train-mode batch norm then spreads that
one element's gradient over its whole channel and everything below it, and the
float32 gradient misses the float64 one by 1e-3 to 5e-2 in any framework (PyTorch's
own float32 run does too, on other seeds). So every channel (or unit) of a layer
followed by a ReLU is made either "on" (every input at least MARGIN above 0: the ReLU
passes everything) or "off" (every input at least MARGIN below 0), by its bias; a
stem channel with a max-pool window whose two largest values are closer than
TIE x its spread is made off. Both branches of every ReLU and of the max pool stay
exercised, and no float32 result can take another branch than float64.

Per case the file holds, for each compared tensor T (the outputs `y_eval`, `y_train`,
the input gradient `dx`, and a few parameter gradients `d<name>`): `T` = the float64
reference at SAMPLE evenly spaced flat indices (floor(i * numel / SAMPLE)), as float32;
and in the metadata `scale.T` (max |reference| over the whole tensor) and `err32.T`
(PyTorch float32's max abs error over the whole tensor, divided by that scale).
"""
import argparse
import copy
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from safetensors.torch import save_file

MARGIN = 0.25  # in units of the batch-normalised activation
TIE = 1e-5
SAMPLE = 1024
MASK64 = (1 << 64) - 1

RESNET_CASES = [(0, 48, 1), (1, 64, 2), (2, 80, 8), (3, 96, 2), (4, 112, 1), (5, 128, 8),
                (6, 160, 2), (7, 192, 1), (8, 224, 2), (9, 256, 2), (10, 128, 2), (11, 64, 8)]
# Below 129 cells the last map is 1 x 1: batch norm then has `batch` values per channel,
# and with 2 it normalises to +-1 whatever the input (no gradient to speak of).
MAP_CASES = [(0, 144, 2), (1, 80, 8), (2, 160, 2), (3, 144, 1), (4, 128, 8), (5, 192, 2),
             (6, 192, 1), (7, 224, 2), (8, 256, 2), (9, 256, 1), (10, 48, 8), (11, 512, 2),
             (12, 64, 8)]
RESNET_GRADS = ["conv1.weight", "bn1.weight", "layer1.0.conv1.weight",
                "layer2.0.downsample.0.weight", "layer3.0.downsample.0.weight",
                "layer3.1.conv2.weight", "layer4.1.bn2.weight", "fc.weight", "fc.bias"]
MAP_CH = [5, 32, 64, 128, 128, 256, 256, 256]
MAP_GRADS = ["0.weight", "0.bias", "1.weight", "3.weight", "9.weight", "18.weight",
             "22.weight", "24.weight"]
MAP_BINARY = 5033165  # 0.3 * 2^24, rounded up: a map cell is 1 when its hash is below


def fnv1a(s):
    h = 0xCBF29CE484222325
    for b in s.encode():
        h = ((h ^ b) * 0x100000001B3) & MASK64
    return h


def splitmix(z):
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def hash24(seed, name, n):
    """24-bit integers, one per index, from (seed, name)."""
    key = (fnv1a(name) ^ ((seed * 0x9E3779B97F4A7C15) & MASK64)) & MASK64
    with np.errstate(over="ignore"):
        z = splitmix(np.uint64(key) + np.arange(n, dtype=np.uint64))
    return (z >> np.uint64(40)).astype(np.int64)


def hashed(seed, name, shape, scale=1.0, offset=0.0):
    """offset + scale * u, u uniform in [-1, 1) on a 2^-23 grid, all in float32."""
    n = int(np.prod(shape))
    u = hash24(seed, name, n).astype(np.float32) * np.float32(2.0 ** -23) - np.float32(1.0)
    v = np.float32(offset) + np.float32(scale) * u
    return torch.from_numpy(v.astype(np.float32).reshape(shape))


def fan_scale(shape):
    fan_in = int(np.prod(shape[1:]))
    return float(np.float32(np.sqrt(6.0 / fan_in)))


def base_params(seed, shapes):
    """Every parameter and buffer from the hash; biases after ReLU layers are set later."""
    p = {}
    for name, shape in shapes.items():
        leaf = name.rsplit(".", 1)[-1]
        if leaf == "num_batches_tracked":
            p[name] = torch.zeros((), dtype=torch.int64)
        elif leaf == "running_mean":
            p[name] = hashed(seed, name, shape, 0.1)
        elif leaf == "running_var":
            p[name] = hashed(seed, name, shape, 0.5, 1.0)
        elif len(shape) == 1 and leaf == "weight":  # batch norm
            p[name] = hashed(seed, name, shape, 0.25, 1.0)
        elif leaf == "bias":
            p[name] = hashed(seed, name, shape, 0.1)
        else:
            p[name] = hashed(seed, name, shape, fan_scale(shape))
    return p


def on_off(seed, name, c):
    """Which channels are on (about 70 %)."""
    return hash24(seed, name + ".on", c) >= int(0.3 * (1 << 24))


def bias_for(z, on, per_channel_dims):
    """The bias per channel that puts z + bias at least MARGIN from 0 on its side."""
    lo = z.amin(dim=per_channel_dims)
    hi = z.amax(dim=per_channel_dims)
    b = torch.where(torch.from_numpy(on), MARGIN - lo, -(hi + MARGIN))
    return b.float()


def bn_nobias(x, p, name, train):
    """Batch norm `name` of x without its bias, in float64: with the batch's statistics
    (biased variance) in training mode, else the running ones."""
    if train:
        mean = x.mean(dim=(0, 2, 3), keepdim=True)
        var = x.var(dim=(0, 2, 3), unbiased=False, keepdim=True)
    else:
        mean = p[name + ".running_mean"].double().view(1, -1, 1, 1)
        var = p[name + ".running_var"].double().view(1, -1, 1, 1)
    return (x - mean) / torch.sqrt(var + 1e-5) * p[name + ".weight"].double().view(1, -1, 1, 1)


def pool_ties(y):
    """Per channel: the smallest gap between a 3x3/2 (pad 1) window's two largest values."""
    n, c, h, w = y.shape
    cols = F.unfold(y, 3, padding=1, stride=2).view(n, c, 9, -1)
    top = cols.topk(2, dim=2).values
    return (top[:, :, 0] - top[:, :, 1]).amin(dim=(0, 2))


def resnet_biases(seed, p, x, train):
    """Walks ResNet18 in float64 and sets the biases of bn1 and of every block's bn1 and
    bn2 (the latter with the skip added), and turns off stem channels with pool ties."""
    d = lambda k: p[k].double()
    h = F.conv2d(x.double(), d("conv1.weight"), stride=2, padding=3)
    z = bn_nobias(h, p, "bn1", train)
    on = on_off(seed, "bn1", z.shape[1])
    b = bias_for(z, on, (0, 2, 3))
    r = torch.relu(z + b.double().view(1, -1, 1, 1))
    gaps = pool_ties(r)
    spread = r.std(dim=(0, 2, 3))
    on &= (gaps >= TIE * spread).numpy()
    p["bn1.bias"] = bias_for(z, on, (0, 2, 3))
    h = F.max_pool2d(torch.relu(z + p["bn1.bias"].double().view(1, -1, 1, 1)), 3, 2, 1)
    cin = 64
    for stage, cout in enumerate([64, 128, 256, 512]):
        for blk in range(2):
            s = 2 if stage > 0 and blk == 0 else 1
            n = f"layer{stage + 1}.{blk}."
            z = bn_nobias(F.conv2d(h, d(n + "conv1.weight"), stride=s, padding=1), p, n + "bn1", train)
            p[n + "bn1.bias"] = bias_for(z, on_off(seed, n + "bn1", cout), (0, 2, 3))
            a = torch.relu(z + p[n + "bn1.bias"].double().view(1, -1, 1, 1))
            z2 = bn_nobias(F.conv2d(a, d(n + "conv2.weight"), padding=1), p, n + "bn2", train)
            if s != 1 or cin != cout:
                sk = bn_nobias(F.conv2d(h, d(n + "downsample.0.weight"), stride=s), p, n + "downsample.1", train)
                skip = sk + d(n + "downsample.1.bias").view(1, -1, 1, 1)
            else:
                skip = h
            p[n + "bn2.bias"] = bias_for(z2 + skip, on_off(seed, n + "bn2", cout), (0, 2, 3))
            h = torch.relu(z2 + skip + p[n + "bn2.bias"].double().view(1, -1, 1, 1))
            cin = cout
    return p


def map_model(side):
    layers = []
    for i in range(7):
        layers += [nn.Conv2d(MAP_CH[i], MAP_CH[i + 1], 3, 2, 1), nn.BatchNorm2d(MAP_CH[i + 1]), nn.ReLU()]
    final = side
    for _ in range(7):
        final = (final + 2 - 3) // 2 + 1
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(256 * final * final, 256), nn.ReLU(),
                         nn.Linear(256, 256))


def map_biases(seed, p, x, train):
    """Walks the map encoder in float64 and sets the biases of its seven batch norms and
    of the hidden linear layer."""
    h = x.double()
    for i in range(7):
        c = F.conv2d(h, p[f"{3 * i}.weight"].double(), p[f"{3 * i}.bias"].double(), stride=2, padding=1)
        z = bn_nobias(c, p, str(3 * i + 1), train)
        p[f"{3 * i + 1}.bias"] = bias_for(z, on_off(seed, str(3 * i + 1), z.shape[1]), (0, 2, 3))
        h = torch.relu(z + p[f"{3 * i + 1}.bias"].double().view(1, -1, 1, 1))
    z = h.flatten(1) @ p["22.weight"].double().t()
    scale = z.abs().max().item()
    lo, hi = z.amin(dim=0), z.amax(dim=0)
    on = torch.from_numpy(on_off(seed, "22", z.shape[1]))
    m = MARGIN * scale / 4
    p["22.bias"] = torch.where(on, m - lo, -(hi + m)).float()
    return p


def sample(t):
    flat = t.detach().reshape(-1)
    n = flat.numel()
    k = min(SAMPLE, n)
    idx = torch.tensor([(i * n) // k for i in range(k)], dtype=torch.int64)
    return flat[idx].float().contiguous()


def run(model, p, x, g, dtype, grads, train):
    """Outputs in both modes, and the gradients of sum(y * g) in the mode `train` says."""
    m = copy.deepcopy(model)
    m.load_state_dict(p)
    m = m.to(dtype)
    if train:  # a bias before train-mode batch norm has no gradient: the mean is removed
        grads = [k for k in grads if k != "0.bias"]
    out = {}
    for mode in [False, True]:
        m.train(mode)
        xg = x.to(dtype).clone().requires_grad_()
        y = m(xg)
        out["y_train" if mode else "y_eval"] = y.detach().clone()
        if mode == train:
            (y * g.to(dtype)).sum().backward()
            named = dict(m.named_parameters())
            out["dx"] = xg.grad.clone()
            out.update({"d" + k: named[k].grad.clone() for k in grads})
    return out


def case(kind, seed, res, batch):
    if kind == "resnet18":
        model = torchvision.models.resnet18(weights=None)
        grads = RESNET_GRADS
        x = hashed(seed, "x", (batch, 3, res, res))
    else:
        model = map_model(res)
        grads = MAP_GRADS
        x = torch.from_numpy((hash24(seed, "x", batch * 5 * res * res) < MAP_BINARY)
                             .astype(np.float32).reshape(batch, 5, res, res))
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    p = base_params(seed, shapes)
    # Gradients in training mode, except for one image, where train-mode batch norm
    # before the global pool makes them vanish (and a 1 x 1 map has one value per channel).
    train = batch > 1
    p = resnet_biases(seed, p, x, train) if kind == "resnet18" else map_biases(seed, p, x, train)
    g = hashed(seed, "g", (batch, 1000 if kind == "resnet18" else 256))
    ref = run(model, p, x, g, torch.float64, grads, train)
    f32 = run(model, p, x, g, torch.float32, grads, train)
    tensors, meta = {}, {"model": kind, "seed": str(seed), "res": str(res), "batch": str(batch),
                         "sample": str(SAMPLE), "grad_mode": "train" if train else "eval"}
    for k, r in ref.items():
        scale = r.abs().max().item()
        tensors[k] = sample(r)
        meta["scale." + k] = repr(scale)
        meta["err32." + k] = repr((f32[k].double() - r).abs().max().item() / max(scale, 1e-300))
    if kind == "map-encoder":
        biased = [f"{3 * i + 1}.bias" for i in range(7)] + ["22.bias"]
    else:
        biased = [k for k in p if k.endswith(".bias") and ("bn" in k)]
    for k in biased:
        tensors["bias." + k] = p[k].contiguous()
    return tensors, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("outdir")
    ap.add_argument("--only", choices=["resnet18", "map-encoder"])
    a = ap.parse_args()
    os.makedirs(a.outdir, exist_ok=True)
    torch.set_num_threads(2)
    todo = [("resnet18", c) for c in RESNET_CASES] + [("map-encoder", c) for c in MAP_CASES]
    for kind, (seed, res, batch) in todo:
        if a.only and kind != a.only:
            continue
        tensors, meta = case(kind, seed, res, batch)
        name = f"{kind}_s{seed}_r{res}_b{batch}.safetensors"
        save_file(tensors, os.path.join(a.outdir, name), metadata=meta)
        worst = max(float(v) for k, v in meta.items() if k.startswith("err32."))
        print(name, "PyTorch float32's largest relative error", f"{worst:.2e}")


if __name__ == "__main__":
    main()
