"""scikit-fmm's times on the bundled fast-marching grids, for comparing with
`cargo xtask bench fmm` in the same session.

  python xtask/peers/skfmm_fmm.py [REPEAT] > skfmm.jsonl   (needs numpy and scikit-fmm)
  cargo xtask bench fmm --peer-fmm skfmm.jsonl

Called as Active Neural SLAM calls it: the traversable mask as a masked array, the
goal set to 0, `skfmm.distance(phi, dx=1, order=k)`. House 512 and empty 512 from
data/peers/fmm/, and house 1024 (the 512 grid upsampled 2x, each cell 2 x 2, with the
goal at twice its cell), as the bench builds it. Prints one JSON line per case: the
median and min in milliseconds.
"""
import json, pathlib, sys, time
import numpy as np, skfmm

root = pathlib.Path(__file__).resolve().parents[2] / "data/peers/fmm"
cases = json.load(open(root / "fmm_cases.json"))
repeat = int(sys.argv[1]) if len(sys.argv) > 1 else 30


def pgm(path):
    data = path.read_bytes()
    parts = data.split(maxsplit=4)
    w, h = int(parts[1]), int(parts[2])
    return np.frombuffer(parts[4][-w * h:], np.uint8).reshape(h, w) > 127


def time_case(name, free, goal, order):
    phi = np.ones(free.shape)
    phi[goal] = 0
    phi = np.ma.MaskedArray(phi, ~free)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        skfmm.distance(phi, dx=1, order=order)
        ts.append(1e3 * (time.perf_counter() - t0))
    ts.sort()
    print(json.dumps({"case": name, "order": order, "median_ms": round(ts[len(ts) // 2], 3),
                      "min_ms": round(ts[0], 3)}))


for name in ("grid_house_512", "grid_empty_512"):
    c = cases[name]
    free = pgm(root / c["pgm"])
    goal = tuple(c["goal_row_col"])
    for order in (2, 1):
        time_case(name, free, goal, order)
    if name == "grid_house_512":
        big = np.repeat(np.repeat(free, 2, axis=0), 2, axis=1)
        for order in (2, 1):
            time_case("grid_house_1024", big, (2 * goal[0], 2 * goal[1]), order)
