"""PyTorch side of `cargo xtask bench nn`, for a side-by-side comparison.

Runs the same cases with the same protocol as `xtask/src/bench_nn.rs`
(one warm-up, then at least 5 samples and 2 s; `--quick`: 2 samples,
50 ms) and prints one JSON line per figure, which
`cargo xtask bench nn --peer-nn FILE` reads in place of the built-in
medians. Optional: the project itself never needs Python.

    pip install torch torchvision
    MALLOC_MMAP_THRESHOLD_=33554432 python xtask/peers/torch_nn.py > target/bench/torch_nn.jsonl

or, timed case by case between our own figures (the bench starts this
script with `--serve` and sets the malloc threshold itself):

    cargo xtask bench nn --peer-python PATH/TO/python

LEXO_BENCH_NN_ONLY=NAME[,NAME...] keeps the cases whose name contains any
of the NAMEs, as it does for `cargo xtask bench nn`.

ResNet18 = torchvision resnet18(weights=None); "fwd" = eval mode under
no_grad; "train" = train-mode forward, backward of the mean output and an
Adam step. Map encoder = 7 x (conv 3x3 s2 p1, batch norm, ReLU), channels
5-32-64-128-128-256-256-256, Linear(256 (side / 128)^2, 256), ReLU,
Linear(256, 256), at 128 (batch 2 and 8), 256 and 512 (batch 1 and 8);
"fwd_bwd" = train-mode forward and backward of the mean output; the
map encoder's convolutions are also timed one by one (batch 1).
Option-critic = `agent::oc::OptionCriticNet` at its defaults with ResNet18
trained (`net.rgb_trainable = true`): the map encoder at 128 (Linear(256,
256) after the convolutions), ResNet18 without its fc (512 features) at
64 or 128 px, the trunk Linear(256 + 512 + 3, 256) + ReLU over the
concatenated features and the agent's state, and the heads (values 2,
terminations 2 through a sigmoid, goal mean 2, angle mean 1); its "train"
is a PPO update's step on 32 states: eval-mode batch norm (PPO runs on the
rollout's statistics), backward of the heads' mean output, an Adam step.
"""

import json
import os
import sys
import time

import torch
import torchvision


def map_encoder(side=512):
    """The map encoder for `side` x `side` maps: seven stride-2 convolutions
    leave 256 channels of (side / 128)^2 cells."""
    layers, cin = [], 5
    for cout in [32, 64, 128, 128, 256, 256, 256]:
        layers += [torch.nn.Conv2d(cin, cout, 3, 2, 1), torch.nn.BatchNorm2d(cout), torch.nn.ReLU()]
        cin = cout
    flat = 256 * (side // 128) ** 2
    layers += [torch.nn.Flatten(), torch.nn.Linear(flat, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256)]
    return torch.nn.Sequential(*layers)


class OptionCritic(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.map = map_encoder(128)
        self.rgb = torchvision.models.resnet18(weights=None)
        self.rgb.fc = torch.nn.Identity()
        self.trunk = torch.nn.Linear(256 + 512 + 3, 256)
        self.value = torch.nn.Linear(256, 2)
        self.beta = torch.nn.Linear(256, 2)
        self.nav_mean = torch.nn.Linear(256, 2)
        self.look_mean = torch.nn.Linear(256, 1)

    def forward(self, inputs):
        maps, rgb, state = inputs
        t = torch.relu(self.trunk(torch.cat([self.map(maps), self.rgb(rgb), state], 1)))
        return torch.cat([self.value(t), torch.sigmoid(self.beta(t)), self.nav_mean(t), self.look_mean(t)], 1)


def oc_inputs(batch, rgb_side):
    maps = (torch.rand(batch, 5, 128, 128) < 0.3).float()
    rgb = torch.rand(batch, 3, rgb_side, rgb_side)
    yaw = torch.rand(batch) * 6.283185307179586
    state = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.rand(batch)], 1)
    return (maps, rgb, state)


def samples(f, min_samples, min_time):
    """One warm-up call, then timed calls until there are `min_samples` of
    them and `min_time` seconds have passed (as `xtask/src/bench_nn.rs`)."""
    f()
    out, start = [], time.perf_counter()
    while len(out) < min_samples or time.perf_counter() - start < min_time:
        t = time.perf_counter()
        f()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def summary(out):
    out = sorted(out)
    n = len(out)
    median = out[n // 2] if n % 2 else 0.5 * (out[n // 2 - 1] + out[n // 2])
    return {"median": median, "min": out[0], "max": out[-1]}


def figures(model, x, adam, train_mode=True):
    """The case's two timed steps by figure name: "fwd" (eval mode, no
    gradient) and "train" (with an Adam step) or "fwd_bwd" (without).
    Each sets its own mode (the bench alternates them round by round),
    walking the modules only when the mode changes."""

    def fwd():
        if model.training:
            model.eval()
        with torch.no_grad():
            model(x)

    opt = torch.optim.Adam(model.parameters()) if adam else None

    def train():
        if model.training != train_mode:
            model.train(train_mode)
        for p in model.parameters():
            p.grad = None
        model(x).mean().backward()
        if opt is not None:
            opt.step()

    return {"fwd": fwd, ("train" if adam else "fwd_bwd"): train}


def cases():
    """Every case, in the bench's order, by name: a function building its
    figures (models and inputs are built only when asked for)."""
    out = {}
    for size in [64, 128, 256]:
        for batch in [1, 8]:
            out[f"resnet18_{size}_b{batch}"] = lambda size=size, batch=batch: figures(
                torchvision.models.resnet18(weights=None), torch.randn(batch, 3, size, size), True
            )
    for side in [128, 256, 512]:
        # At 128 the last layer's output is one cell: batch norm in train
        # mode needs two images.
        for batch in [2 if side == 128 else 1, 8]:
            out[f"map_encoder_{side}_b{batch}"] = lambda side=side, batch=batch: figures(
                map_encoder(side), torch.rand(batch, 5, side, side), False
            )
    cin, side = 5, 512
    for k, cout in enumerate([32, 64, 128, 128, 256, 256, 256]):
        out[f"map_conv{k}_{cin}x{cout}_{side}"] = lambda cin=cin, cout=cout, side=side: figures(
            torch.nn.Conv2d(cin, cout, 3, 2, 1), torch.rand(1, cin, side, side), False
        )
        cin, side = cout, (side + 1) // 2
    for rgb_side in [64, 128]:
        out[f"oc_rgb_trainable_{rgb_side}_b32"] = lambda rgb_side=rgb_side: figures(
            OptionCritic(), oc_inputs(32, rgb_side), True, False
        )
    return out


def serve():
    """`--serve`: one JSON request a line on stdin (`case`, `threads`,
    `figure`, `min_samples`, `min_time_s`), one JSON answer a line on
    stdout: `{"samples": [ms, ...]}`, or `{"error": "..."}`. This is how
    `cargo xtask bench nn --peer-python PY` times PyTorch between its own
    figures, case by case."""
    known, built = cases(), {}
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            name = req["case"]
            if name not in known:
                raise KeyError(f"unknown case {name!r}")
            if name not in built:
                built[name] = known[name]()
            torch.set_num_threads(int(req["threads"]))
            f = built[name][req["figure"]]
            answer = {"samples": samples(f, int(req["min_samples"]), float(req["min_time_s"]))}
        except Exception as e:  # the answer names it; the bench stops with it
            answer = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(answer), flush=True)


def main():
    if "--serve" in sys.argv:
        serve()
        return
    min_samples, min_time = (2, 0.05) if "--quick" in sys.argv else (5, 2.0)
    # As `cargo xtask bench nn`: LEXO_BENCH_NN_ONLY keeps the cases whose
    # name contains any of its comma-separated parts.
    only = [p.strip() for p in os.environ.get("LEXO_BENCH_NN_ONLY", "").split(",") if p.strip()]
    torch.manual_seed(0)
    for threads in [1, 2]:
        torch.set_num_threads(threads)
        for name, build in cases().items():
            if only and not any(p in name for p in only):
                continue
            for figure, f in build().items():
                s = summary(samples(f, min_samples, min_time))
                print(json.dumps({"case": name, "threads": threads, "figure": figure, **s}), flush=True)


if __name__ == "__main__":
    main()
