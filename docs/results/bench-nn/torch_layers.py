# Per-layer (conv + BN + ReLU, eval) forward times of the map encoder in PyTorch: python torch_layers.py THREADS [BATCH] [SIDE]
import torch, time, sys
t = int(sys.argv[1]); b = int(sys.argv[2]) if len(sys.argv) > 2 else 8; s0 = int(sys.argv[3]) if len(sys.argv) > 3 else 128
torch.set_num_threads(t)
chans = [32, 64, 128, 128, 256, 256, 256]
cin, side = 5, s0
tot = 0
with torch.no_grad():
    for k, cout in enumerate(chans):
        m = torch.nn.Sequential(torch.nn.Conv2d(cin, cout, 3, 2, 1), torch.nn.BatchNorm2d(cout), torch.nn.ReLU()).eval()
        x = torch.rand(b, cin, side, side)
        for _ in range(5): m(x)
        ts = []
        t0 = time.perf_counter()
        while len(ts) < 30 or time.perf_counter() - t0 < 1.0:
            a = time.perf_counter(); m(x); ts.append((time.perf_counter() - a) * 1e3)
        ts.sort(); med = ts[len(ts)//2]; tot += med
        out = (side + 1) // 2
        print(f"layer {k} {cin}x{cout} in {side}: {med:.3f} ms  {2*b*cout*out*out*cin*9/med/1e6:.1f} GFLOP/s")
        cin, side = cout, out
print(f"total {tot:.3f} ms")
