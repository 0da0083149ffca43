"""The folded table of docs/benchmarks.md from one `bench nn --peer-python` run's output.

    python table_of_run.py live_avx512_<commit>_r4.txt

Prints one row per case: ours and PyTorch's pooled medians (ms), the paired and
pooled speed-ups, the rounds, and for the training cases (a whole model's
`train` or `fwd_bwd`) our time over PyTorch's (the paired figure's
inverse) against the 0.8x target. Then
the counts the text quotes: named figures below 1.0x (paired, pooled),
training cases at the target, single layers below 1.0x.
"""
import re
import sys

rows = []
for line in open(sys.argv[1]):
    if not line.startswith("| ") or line.startswith("| case") or "interleaved" not in line:
        continue
    c = [x.strip() for x in line.strip().strip("|").split("|")]
    case, thr, ours, peer = c[0], int(c[1]), float(c[3]), float(c[7])
    m = re.match(r"([\d.]+)x paired, ([\d.]+)x pooled \(rounds (.*)\)", c[8])
    rows.append((case, thr, ours, peer, float(m[1]), float(m[2]), m[3]))

print("| case | threads | ours | PyTorch | paired | pooled | rounds | ours / PyTorch (target 0.8) |")
print("|---|---|---|---|---|---|---|---|")
named = [0, 0, 0]
train = [0, 0]
layers = [0, 0]
for case, thr, ours, peer, paired, pooled, rounds in rows:
    layer = case.startswith("map_conv")
    training = not layer and case.split()[-1] in ("train", "fwd_bwd")
    target = "-"
    if training:
        r = 1.0 / paired
        met = r <= 0.8
        target = f"{r:.2f} {'met' if met else 'missed'}"
        train[0] += 1
        train[1] += met
    if layer:
        layers[0] += 1
        layers[1] += paired < 1.0
    else:
        named[0] += 1
        named[1] += paired < 1.0
        named[2] += pooled < 1.0
    print(f"| {case} | {thr} | {ours:.3f} | {peer:.3f} | {paired:.2f}x | {pooled:.2f}x | {rounds} | {target} |")
print()
print(f"named figures below 1.0x: {named[1]} of {named[0]} paired, {named[2]} pooled")
print(f"training cases at the 0.8x target: {train[1]} of {train[0]}")
print(f"single layers below 1.0x (paired): {layers[1]} of {layers[0]}")
for case, thr, ours, peer, paired, pooled, rounds in rows:
    if not case.startswith("map_conv") and (paired < 1.0 or pooled < 1.0):
        print(f"  below: {case} {thr} thr: {paired:.2f}x paired, {pooled:.2f}x pooled ({rounds})")
