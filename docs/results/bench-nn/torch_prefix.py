# Cumulative forward times of torch_nn.map_encoder(SIDE)[:3k], k = 1..7 (eval): python torch_prefix.py THREADS [BATCH] [SIDE]
import torch, time, sys
import os; sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', '..', '..', 'xtask', 'peers'))  # torch_nn.map_encoder
from torch_nn import map_encoder
t = int(sys.argv[1]); b = int(sys.argv[2]) if len(sys.argv) > 2 else 8; s0 = int(sys.argv[3]) if len(sys.argv) > 3 else 128
torch.set_num_threads(t)
torch.manual_seed(0)
m = map_encoder(s0).eval()
x = torch.rand(b, 5, s0, s0)
def tm(f):
    for _ in range(10): f()
    ts = []
    t0 = time.perf_counter()
    while len(ts) < 50 or time.perf_counter() - t0 < 1.0:
        a = time.perf_counter(); f(); ts.append((time.perf_counter() - a) * 1e3)
    ts.sort(); return ts[len(ts)//2]
with torch.no_grad():
    prev = 0
    for k in range(1, 8):
        sub = m[:3*k]
        v = tm(lambda: sub(x))
        print(f"layers 0..{k-1}: {v:.3f} ms  (layer {k-1}: {v-prev:.3f})")
        prev = v
    print(f"whole: {tm(lambda: m(x)):.3f} ms")
