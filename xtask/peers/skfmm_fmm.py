"""scikit-fmm's times on the bundled fast-marching grids, for comparing with
`cargo xtask bench fmm` in the same session.

  python xtask/peers/skfmm_fmm.py [REPEAT] > skfmm.jsonl   (needs numpy and scikit-fmm)
  cargo xtask bench fmm --peer-fmm skfmm.jsonl

or, timed case by case between our own figures:

  cargo xtask bench fmm --peer-python PATH/TO/python       (runs this script with --serve)

Called as Active Neural SLAM calls it: the traversable mask as a masked array, the
goal set to 0, `skfmm.distance(phi, dx=1, order=k)`. House 512 and empty 512 from
data/peers/fmm/, and house 1024 (the 512 grid upsampled 2x, each cell 2 x 2, with the
goal at twice its cell), as the bench builds it. Prints one JSON line per case: the
median and min in milliseconds.
"""
import json, pathlib, sys, time
import numpy as np, skfmm

root = pathlib.Path(__file__).resolve().parents[2] / "data/peers/fmm"


def pgm(path):
    data = path.read_bytes()
    parts = data.split(maxsplit=4)
    w, h = int(parts[1]), int(parts[2])
    return np.frombuffer(parts[4][-w * h:], np.uint8).reshape(h, w) > 127


def grids():
    """The cases' masked arrays by name, in the bench's order."""
    cases = json.load(open(root / "fmm_cases.json"))
    out = {}
    for name in ("grid_house_512", "grid_empty_512"):
        c = cases[name]
        free = pgm(root / c["pgm"])
        goal = tuple(c["goal_row_col"])
        out[name] = (free, goal)
        if name == "grid_house_512":
            big = np.repeat(np.repeat(free, 2, axis=0), 2, axis=1)
            out["grid_house_1024"] = (big, (2 * goal[0], 2 * goal[1]))
    phis = {}
    for name, (free, goal) in out.items():
        phi = np.ones(free.shape)
        phi[goal] = 0
        phis[name] = np.ma.MaskedArray(phi, ~free)
    return phis


def solve_ms(phi, order):
    t0 = time.perf_counter()
    skfmm.distance(phi, dx=1, order=order)
    return 1e3 * (time.perf_counter() - t0)


def serve(phis):
    """`--serve`: one JSON request a line on stdin (`case`, `order`,
    `min_samples`, `min_time_s`), one JSON answer a line on stdout:
    `{"samples": [ms, ...]}` after one warm-up solve, or `{"error": "..."}`."""
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            phi, order = phis[req["case"]], int(req["order"])
            min_samples, min_time = int(req["min_samples"]), float(req["min_time_s"])
            solve_ms(phi, order)
            ts, start = [], time.perf_counter()
            while len(ts) < min_samples or time.perf_counter() - start < min_time:
                ts.append(solve_ms(phi, order))
            answer = {"samples": ts}
        except Exception as e:  # the answer names it; the bench stops with it
            answer = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(answer), flush=True)


def main():
    phis = grids()
    if "--serve" in sys.argv:
        serve(phis)
        return
    repeat = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    for name, phi in phis.items():
        for order in (2, 1):
            ts = sorted(solve_ms(phi, order) for _ in range(repeat))
            print(json.dumps({"case": name, "order": order, "median_ms": round(ts[len(ts) // 2], 3),
                              "min_ms": round(ts[0], 3)}))


if __name__ == "__main__":
    main()
